use serde::{Deserialize, Serialize};
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObstacleClass { Building, Wall, Pole, Tree, Bollard, ParkedVehicle, Curb }
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ObstacleShape {
    Circle { center: [f64; 2], radius_m: f64 },
    /// Oriented rectangle.
    Box { center: [f64; 2], half_length_m: f64, half_width_m: f64, yaw_rad: f64 },
    /// Convex polygon, vertices counter-clockwise.
    Polygon { points: Vec<[f64; 2]> },
}
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Obstacle { pub shape: ObstacleShape, pub height_m: f64, pub class: ObstacleClass }
