//! coral-sim: the simulator core of coral.
//!
//! A pure-Rust replacement for the parts of CARLA that the CORAL study uses:
//! a road map with a lane graph and traffic lights ([`map`]) loaded from
//! OpenDRIVE files ([`xodr`]) or built in, a static scene
//! of obstacles ([`scene`]), route planning ([`route`]) and episode sampling
//! ([`episode`]), a vehicle model ([`vehicle`]), a polar LiDAR histogram
//! ([`lidar`]), a semantic front camera ([`camera`]), per-step events and
//! termination, other road users ([`traffic`]), and batched stepping of many
//! environments across threads.
//!
//! Coordinates follow OpenDRIVE: x east, y north, headings counter-clockwise
//! from +x in radians, distances in metres, time in seconds.

pub mod agents;
pub mod batch;
pub mod camera;
pub mod config;
pub mod env;
pub mod episode;
pub mod error;
pub mod geom;
pub mod layout;
pub mod lidar;
pub mod map;
pub mod quantities;
pub mod route;
pub mod scene;
pub mod termination;
pub mod town;
pub mod traffic;
pub mod vehicle;
pub mod world;
pub mod xodr;

#[cfg(test)]
mod test_maps;

pub use error::{Result, SimError};
