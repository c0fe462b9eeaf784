//! Fuzzes the OpenDRIVE loader: any UTF-8 input must load or fail with an
//! error, never panic; whatever loads must build into a `Map` and a `Scene`.
//!
//! Run from `crates/coral-sim`:
//! `cargo +nightly fuzz run xodr_load fuzz/corpus/xodr_load -- -dict=fuzz/xodr.dict`

#![no_main]

use coral_sim::map::Map;
use coral_sim::scene::Scene;
use coral_sim::xodr::{load_str, XodrOptions};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(xml) = std::str::from_utf8(data) else { return };
    // Every fourth input also derives sidewalks and synthesizes the scene
    // (slower); the rest exercise parsing, geometry, the graph and lights.
    let full = data.len() % 4 == 0;
    let opts = XodrOptions { synthesize_scene: full, derive_sidewalks: full, ..XodrOptions::default() };
    if let Ok(m) = load_str(xml, "fuzz", &opts) {
        Map::build(m.map).expect("a loaded map builds");
        Scene::new(m.obstacles).expect("synthesized obstacles are valid");
    }
});
