//! The shared CARLA towns the town tests drive: `../shared/maps/carla`
//! beside the repository. A checkout without `../shared` skips them, each
//! absent file named on a SKIPPED line.

// Each test binary compiles this module and uses a part of it.
#![allow(dead_code)]

use std::path::PathBuf;

use coral_sim::world::World;

/// The shared towns, in the order the tests report them.
pub const TOWNS: [&str; 5] = ["Town01", "Town02", "Town05", "Town06", "Town07"];

/// `town`'s OpenDRIVE file, or `None` after a SKIPPED line when it is absent.
pub fn path(town: &str) -> Option<PathBuf> {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../../../shared/maps/carla/{town}.xodr"));
    if p.is_file() {
        Some(p)
    } else {
        eprintln!("SKIPPED: {} is absent", p.display());
        None
    }
}

/// Each shared town that is present, loaded as it is needed (one in memory
/// at a time), with its name.
pub fn towns() -> impl Iterator<Item = (&'static str, World)> {
    TOWNS.into_iter().filter_map(|town| {
        let p = path(town)?;
        let w = World::from_xodr(&p, &Default::default()).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        Some((town, w))
    })
}
