//! Camera tests: expected pixels computed by hand from the pinhole model
//! (default camera: 160 x 80, f = 80 px, principal point (80, 40), 1.7 m
//! high, no pitch), the ground raster against `Map::surface_at`, and the
//! batch's buffers.

use std::sync::Arc;

use super::raster::GroundRaster;
use super::*;
use crate::batch::{BatchEnv, EpisodeSource, RUNNING};
use crate::config::EnvConfig;
use crate::map::tests::two_way_road;
use crate::map::{Map, Surface};
use crate::scene::Obstacle;
use crate::traffic::{AgentBody, AgentKind, VEHICLE_HEIGHT_M};

const ROAD: u8 = SemanticClass::Road as u8;
const MARK: u8 = SemanticClass::LaneMarking as u8;
const SIDEWALK: u8 = SemanticClass::Sidewalk as u8;
const TERRAIN: u8 = SemanticClass::Terrain as u8;
const SKY: u8 = SemanticClass::Sky as u8;
const BUILDING: u8 = SemanticClass::Building as u8;
const POLE: u8 = SemanticClass::Pole as u8;
const VEHICLE: u8 = SemanticClass::Vehicle as u8;

const F: f64 = 80.0;
const CX: f64 = 80.0;
const CY: f64 = 40.0;
const ZC: f64 = 1.7;

/// Ground distance ahead of the camera seen by row `v` (below the horizon).
fn row_x(v: usize) -> f64 {
    ZC * F / (v as f64 + 0.5 - CY)
}

/// Lateral offset (left positive) seen by column `u` at distance `x`.
fn col_y(u: usize, x: f64) -> f64 {
    x * (CX - (u as f64 + 0.5)) / F
}

fn cam() -> Camera {
    Camera::new(CameraConfig { enabled: true, ..Default::default() }).unwrap()
}

fn render(c: &mut Camera, w: &World, x: f64, y: f64, yaw: f64) -> Vec<u8> {
    let mut out = vec![0u8; c.width() * c.height()];
    c.render(w, Vec2::new(x, y), yaw, &mut out).unwrap();
    out
}

fn building(cx: f64, cy: f64, hl: f64, hw: f64, h: f64) -> Obstacle {
    Obstacle {
        shape: ObstacleShape::Box { center: [cx, cy], half_length_m: hl, half_width_m: hw, yaw_rad: 0.0 },
        height_m: h,
        class: ObstacleClass::Building,
    }
}

#[test]
fn class_names_follow_the_ids() {
    for (i, c) in SemanticClass::ALL.iter().enumerate() {
        assert_eq!(*c as usize, i);
        assert_eq!(c.name(), CLASS_NAMES[i]);
    }
    assert_eq!(SemanticClass::of_obstacle(ObstacleClass::Curb), None);
    assert_eq!(SemanticClass::of_obstacle(ObstacleClass::Bollard), Some(SemanticClass::Pole));
}

/// The expected ground class of a point of `two_way_road`: driving lanes
/// |y| <= 3.5, sidewalks out to 5.5, a broken centre line (dashes where
/// x mod 9 < 3, phased from x = 0) and solid edge lines at |y| = 3.5. `None`
/// within `margin` of any class boundary, where the 0.1 m cells may fall
/// either way.
fn expected_ground(x: f64, y: f64, len: f64, margin: f64) -> Option<u8> {
    let near = |a: f64, b: f64| (a - b).abs() < margin;
    let half_mark = 0.5 * raster::MARK_WIDTH_M;
    for edge in [-3.5, 3.5] {
        if near(y, edge - half_mark) || near(y, edge + half_mark) {
            return None;
        }
        if (y - edge).abs() < half_mark && (0.0..=len).contains(&x) {
            return Some(MARK);
        }
    }
    let phase = x.rem_euclid(raster::DASH_PERIOD_M);
    if (near(y, -half_mark) || near(y, half_mark)) && (0.0..=len).contains(&x) {
        return None;
    }
    if y.abs() < half_mark && (0.0..=len).contains(&x) {
        if near(phase, 0.0) || near(phase, raster::DASH_M) || near(phase, raster::DASH_PERIOD_M) {
            return None;
        }
        return Some(if phase < raster::DASH_M { MARK } else { ROAD });
    }
    if near(x, 0.0) || near(x, len) || near(y.abs(), 5.5) {
        return None;
    }
    if !(0.0..=len).contains(&x) {
        return Some(TERRAIN);
    }
    Some(if y.abs() < 3.5 { ROAD } else if y.abs() < 5.5 { SIDEWALK } else { TERRAIN })
}

#[test]
fn straight_road_renders_the_expected_trapezoid() {
    let len = 300.0;
    let w = World::new(two_way_road(len), vec![]).unwrap();
    let mut c = cam();
    // Vehicle centre on the eastbound lane's centreline (y = -1.75), heading
    // east: the camera is at x = 11.6.
    let (x0, y0) = (10.0, -1.75);
    let img = render(&mut c, &w, x0, y0, 0.0);
    let px = |v: usize, u: usize| img[v * 160 + u];

    // Row 40's ray reaches the ground 272 m ahead (beyond the 100 m far
    // plane); row 41's 90.7 m ahead. Everything above is sky.
    assert!((0..=40).all(|v| (0..160).all(|u| px(v, u) == SKY)), "sky down to row 40");
    assert!((row_x(41) - 90.667).abs() < 1e-3);
    assert!((0..160).all(|u| px(41, u) != SKY), "ground from row 41");

    // Row 79 (bottom) sees the ground 1.7 * 80 / 39.5 = 3.443 m ahead. The
    // right road edge (y = -3.5, 1.75 m right of the camera) projects to
    // u + 0.5 = 80 + 80 * 1.75 / 3.443 = 120.66. Its solid mark covers
    // y in [-3.575, -3.425], widened to at most [-3.625, -3.375] by the
    // cells: road certainly left of u + 0.5 = 80 + 80 * 1.625 / 3.443 =
    // 117.76, mark at u = 120 (y = -3.49), sidewalk right of 80 + 80 *
    // 1.875 / 3.443 = 123.57.
    let x = row_x(79);
    assert!((x - 3.443).abs() < 1e-3);
    assert!((0..=117).all(|u| px(79, u) == ROAD || px(79, u) == MARK), "road left of the edge");
    assert!((60..=117).all(|u| px(79, u) == ROAD));
    assert_eq!(px(79, 120), MARK);
    assert!((124..160).all(|u| px(79, u) == SIDEWALK), "sidewalk right of the edge");

    // Row 50: 1.7 * 80 / 10.5 = 12.95 m ahead. The left road edge (5.25 m
    // left of the camera) at u + 0.5 = 80 - 80 * 5.25 / 12.95 = 47.56, the
    // left sidewalk's outer edge (7.25 m) at 35.2: terrain left of it.
    let x = row_x(50);
    assert!((x - 12.952).abs() < 1e-3);
    assert!((0..=34).all(|u| px(50, u) == TERRAIN));
    assert!((38..=44).all(|u| px(50, u) == SIDEWALK));

    // Every ground pixel against the geometry, except within 0.15 m of a
    // class boundary (cells are 0.1 m).
    let (cam_x, cam_y) = (x0 + 1.6, y0);
    let mut checked = 0;
    for v in 41..80 {
        for u in 0..160 {
            let x = row_x(v);
            let (wx, wy) = (cam_x + x, cam_y + col_y(u, x));
            if let Some(want) = expected_ground(wx, wy, len, 0.15) {
                assert_eq!(px(v, u), want, "row {v} col {u}: ground point ({wx:.3}, {wy:.3})");
                checked += 1;
            }
        }
    }
    assert!(checked > 5000, "{checked}");
    assert!(img.contains(&MARK));
}

#[test]
fn left_in_the_world_is_left_in_the_image() {
    // Heading west on the westbound lane (y = +1.75) the sidewalk at
    // y in [3.5, 5.5] is on the right, as the southern one is heading east.
    let w = World::new(two_way_road(300.0), vec![]).unwrap();
    let mut c = cam();
    let west = render(&mut c, &w, 200.0, 1.75, std::f64::consts::PI);
    assert!((124..160).all(|u| west[79 * 160 + u] == SIDEWALK));
    // A building north of the road: on the left heading east, on the right
    // heading west.
    let w = World::new(two_way_road(300.0), vec![building(40.0, 15.0, 5.0, 3.0, 10.0)]).unwrap();
    for (x, yaw, left) in [(10.0, 0.0, true), (70.0, std::f64::consts::PI, false)] {
        let img = render(&mut c, &w, x, 0.0, yaw);
        let cols: Vec<usize> = (0..img.len()).filter(|&i| img[i] == BUILDING).map(|i| i % 160).collect();
        assert!(!cols.is_empty());
        assert!(cols.iter().all(|&u| (u < 80) == left), "heading {yaw}: columns {cols:?}");
    }
}

/// A camera standing off the road (y = 50, heading east) so that obstacles
/// can stand anywhere around it.
const OFF: (f64, f64) = (10.0, 50.0);

#[test]
fn an_obstacle_ahead_covers_the_expected_pixels() {
    // Camera at x = 11.6. A 4 m building whose front face is 20 m ahead
    // (x = 31.6) and spans 2 m either side.
    let cam_x = OFF.0 + 1.6;
    let b = building(cam_x + 21.0, OFF.1, 1.0, 2.0, 4.0);
    let w = World::new(two_way_road(300.0), vec![b]).unwrap();
    let img = render(&mut cam(), &w, OFF.0, OFF.1, 0.0);
    let px = |v: usize, u: usize| img[v * 160 + u];
    // Columns: u + 0.5 in [80 - 80 * 2 / 20, 80 + 80 * 2 / 20] = [72, 88],
    // i.e. 72..=87. Rows: top 40 - 80 * (4 - 1.7) / 20 = 30.8, foot
    // 40 + 80 * 1.7 / 20 = 46.8, so centres 31.5..=46.5: rows 31..=46.
    for v in 0..80 {
        for u in 0..160 {
            let inside = (72..=87).contains(&u) && (31..=46).contains(&v);
            assert_eq!(px(v, u) == BUILDING, inside, "row {v} col {u}: {}", px(v, u));
        }
    }
    // Off the road: terrain below the horizon around it, sky above.
    assert_eq!(px(47, 80), TERRAIN);
    assert_eq!(px(30, 80), SKY);
}

/// An NPC car of the default ego's size (4.8 m x 2.1 m, 1.5 m high).
fn npc(x: f64, y: f64, yaw: f64) -> AgentBody {
    AgentBody {
        kind: AgentKind::Vehicle,
        center: Vec2::new(x, y),
        yaw_rad: yaw,
        dir: heading_vec(yaw),
        half_length_m: 2.4,
        half_width_m: 1.05,
        height_m: VEHICLE_HEIGHT_M,
        speed_mps: 0.0,
    }
}

fn render_agents(w: &World, agents: &[AgentBody], x: f64, y: f64, yaw: f64) -> Vec<u8> {
    let mut c = cam();
    let mut out = vec![0u8; c.width() * c.height()];
    c.render_with_agents(w, agents, Vec2::new(x, y), yaw, &mut out).unwrap();
    out
}

#[test]
fn agent_kinds_have_classes() {
    assert_eq!(SemanticClass::of_agent(AgentKind::Vehicle), SemanticClass::Vehicle);
}

#[test]
fn an_npc_ahead_covers_the_expected_pixels() {
    // Camera at x = 11.6; an NPC ahead on the camera's axis, its rear face
    // 7.6 m ahead (centre 10 m), 1.05 m either side, 1.5 m high (below the
    // camera, so its top projects below the horizon).
    let cam_x = OFF.0 + 1.6;
    let w = World::new(two_way_road(300.0), vec![]).unwrap();
    let img = render_agents(&w, &[npc(cam_x + 10.0, OFF.1, 0.0)], OFF.0, OFF.1, 0.0);
    // Columns: u + 0.5 in [80 - 80 * 1.05 / 7.6, 80 + 80 * 1.05 / 7.6] =
    // [68.9, 91.1]: 69..=90. Rows: top 40 + 80 * 0.2 / 7.6 = 42.1, foot
    // 40 + 80 * 1.7 / 7.6 = 57.9, so centres 42.5..=57.5: rows 42..=57.
    for v in 0..80 {
        for u in 0..160 {
            let inside = (69..=90).contains(&u) && (42..=57).contains(&v);
            assert_eq!(img[v * 160 + u] == VEHICLE, inside, "row {v} col {u}: {}", img[v * 160 + u]);
        }
    }
    // Crossing the road (heading +y), its side 10 - 1.05 = 8.95 m ahead and
    // 2.4 m either side: columns u + 0.5 in 80 -+ 80 * 2.4 / 8.95 = [58.5,
    // 101.5]: 59..=100; rows: top 40 + 16 / 8.95 = 41.8, foot 40 + 136 /
    // 8.95 = 55.2: 42..=54.
    let img = render_agents(&w, &[npc(cam_x + 10.0, OFF.1, std::f64::consts::FRAC_PI_2)], OFF.0, OFF.1, 0.0);
    for v in 0..80 {
        for u in 0..160 {
            let inside = (59..=100).contains(&u) && (42..=54).contains(&v);
            assert_eq!(img[v * 160 + u] == VEHICLE, inside, "crossing: row {v} col {u}: {}", img[v * 160 + u]);
        }
    }
}

#[test]
fn npcs_and_buildings_hide_one_another() {
    let cam_x = OFF.0 + 1.6;
    // The building of `an_obstacle_ahead_covers_the_expected_pixels`: rows
    // 31..=46, columns 72..=87, front face 20 m ahead.
    let w = World::new(two_way_road(300.0), vec![building(cam_x + 21.0, OFF.1, 1.0, 2.0, 4.0)]).unwrap();
    let static_img = render(&mut cam(), &w, OFF.0, OFF.1, 0.0);
    // Behind the building: hidden, the frame is the static one.
    let behind = npc(cam_x + 30.0, OFF.1, 0.0);
    assert_eq!(render_agents(&w, &[behind], OFF.0, OFF.1, 0.0), static_img);
    // The same NPC without the building is seen (so the check above can fail).
    let open = World::new(two_way_road(300.0), vec![]).unwrap();
    assert!(render_agents(&open, &[behind], OFF.0, OFF.1, 0.0).contains(&VEHICLE));
    // In front of the building: the NPC's pixels (rows 42..=57, columns
    // 69..=90) over the building's, the building's elsewhere.
    let img = render_agents(&w, &[npc(cam_x + 10.0, OFF.1, 0.0)], OFF.0, OFF.1, 0.0);
    for v in 0..80 {
        for u in 0..160 {
            let want = if (69..=90).contains(&u) && (42..=57).contains(&v) {
                VEHICLE
            } else if (72..=87).contains(&u) && (31..=46).contains(&v) {
                BUILDING
            } else {
                static_img[v * 160 + u]
            };
            assert_eq!(img[v * 160 + u], want, "row {v} col {u}");
        }
    }
    // Behind the camera and beyond the far plane: not drawn.
    let hidden = [npc(cam_x - 2.5, OFF.1, 0.0), npc(cam_x + 102.5, OFF.1, 0.0)];
    assert_eq!(render_agents(&open, &hidden, OFF.0, OFF.1, 0.0), render(&mut cam(), &open, OFF.0, OFF.1, 0.0));
}

#[test]
fn a_low_near_obstacle_does_not_hide_a_tall_far_one() {
    let cam_x = OFF.0 + 1.6;
    let bollard = Obstacle {
        shape: ObstacleShape::Circle { center: [cam_x + 5.3, OFF.1], radius_m: 0.3 },
        height_m: 0.8,
        class: ObstacleClass::Bollard,
    };
    let b = building(cam_x + 21.0, OFF.1, 1.0, 2.0, 4.0);
    let w = World::new(two_way_road(300.0), vec![bollard, b]).unwrap();
    let img = render(&mut cam(), &w, OFF.0, OFF.1, 0.0);
    let px = |v: usize, u: usize| img[v * 160 + u];
    // The bollard's front is 5 m ahead in column 80 (its centre line): top
    // 40 + 80 * 0.9 / 5 = 54.4, foot 40 + 80 * 1.7 / 5 = 67.2: rows 54..=66.
    for v in 0..80 {
        let want = if (31..=46).contains(&v) {
            BUILDING
        } else if (54..=66).contains(&v) {
            POLE
        } else if v <= 40 {
            SKY
        } else {
            TERRAIN
        };
        assert_eq!(px(v, 80), want, "row {v}");
    }
}

#[test]
fn nothing_behind_the_camera_is_drawn() {
    let cam_x = OFF.0 + 1.6;
    let empty = World::new(two_way_road(300.0), vec![]).unwrap();
    let reference = render(&mut cam(), &empty, OFF.0, OFF.1, 0.0);
    // Tall boxes just behind the camera plane: centred behind, wide; behind
    // and to both sides; and one whose front face is 1 cm behind the camera.
    let behind = vec![
        building(cam_x - 1.5, OFF.1, 1.0, 4.0, 30.0),
        building(cam_x - 3.0, OFF.1 + 6.0, 2.95, 2.0, 30.0),
        building(cam_x - 3.0, OFF.1 - 6.0, 2.95, 2.0, 30.0),
        building(cam_x - 10.01, OFF.1 + 3.0, 10.0, 1.0, 30.0),
    ];
    let w = World::new(two_way_road(300.0), behind).unwrap();
    assert_eq!(render(&mut cam(), &w, OFF.0, OFF.1, 0.0), reference);
    // Turned around, the camera sees them.
    let back = render(&mut cam(), &w, OFF.0 + 3.2, OFF.1, std::f64::consts::PI);
    assert!(back.contains(&BUILDING));
}

#[test]
fn a_camera_inside_an_obstacle_sees_only_it_above_the_ground() {
    let cam_x = OFF.0 + 1.6;
    let w = World::new(two_way_road(300.0), vec![building(cam_x, OFF.1, 2.0, 2.0, 10.0)]).unwrap();
    let img = render(&mut cam(), &w, OFF.0, OFF.1, 0.0);
    assert!(img.iter().all(|&p| p == BUILDING));
}

#[test]
fn far_plane_clips_obstacles() {
    let cam_x = OFF.0 + 1.6;
    let w = World::new(two_way_road(300.0), vec![building(cam_x + 60.0, OFF.1, 5.0, 20.0, 30.0)]).unwrap();
    let near = Camera::new(CameraConfig { max_range_m: 50.0, ..Default::default() }).unwrap();
    let img = render(&mut near.clone(), &w, OFF.0, OFF.1, 0.0);
    assert!(!img.contains(&BUILDING));
    let img = render(&mut cam(), &w, OFF.0, OFF.1, 0.0);
    assert!(img.contains(&BUILDING));
}

#[test]
fn pitch_moves_the_horizon() {
    let w = World::new(two_way_road(300.0), vec![]).unwrap();
    // Pitched down 10 degrees the horizon is 80 tan(10 deg) = 14.1 px higher:
    // rows 0..=25 see the sky (row 25's centre is 14.5 px above 40).
    let mut c = Camera::new(CameraConfig { pitch_deg: -10.0, ..Default::default() }).unwrap();
    let img = render(&mut c, &w, 10.0, -1.75, 0.0);
    let row_sky = |v: usize| img[v * 160..(v + 1) * 160].iter().all(|&p| p == SKY);
    // Row 26 still reaches the ground beyond the far plane (231 m ahead).
    assert!((0..=26).all(row_sky));
    assert!(!row_sky(27));
    let mut c = Camera::new(CameraConfig { pitch_deg: 10.0, ..Default::default() }).unwrap();
    let img = render(&mut c, &w, 10.0, -1.75, 0.0);
    let row_sky = |v: usize| img[v * 160..(v + 1) * 160].iter().all(|&p| p == SKY);
    // Pitched up, the horizon is at 54.1 and row 55 reaches 100.9 m.
    assert!((0..=55).all(row_sky));
    assert!(!row_sky(56));
}

#[test]
fn bad_configs_name_the_field() {
    let err = |json: &str| EnvConfig::from_json(json).unwrap_err().to_string();
    for (json, field) in [
        (r#"{"camera": {"width_px": 0}}"#, "camera.width_px"),
        (r#"{"camera": {"width_px": 2000}}"#, "camera.width_px"),
        (r#"{"camera": {"height_px": 0}}"#, "camera.height_px"),
        (r#"{"camera": {"height_px": 1025}}"#, "camera.height_px"),
        (r#"{"camera": {"hfov_deg": 0}}"#, "camera.hfov_deg"),
        (r#"{"camera": {"hfov_deg": 170}}"#, "camera.hfov_deg"),
        (r#"{"camera": {"mount_height_m": 0}}"#, "camera.mount_height_m"),
        (r#"{"camera": {"mount_forward_m": 1e9}}"#, "camera.mount_forward_m"),
        (r#"{"camera": {"pitch_deg": -90}}"#, "camera.pitch_deg"),
        (r#"{"camera": {"max_range_m": 0}}"#, "camera.max_range_m"),
        (r#"{"camera": {"max_range_m": 1e6}}"#, "camera.max_range_m"),
        (r#"{"camera": {"widht_px": 10}}"#, "widht_px"),
    ] {
        let e = err(json);
        assert!(e.contains(field), "{json}: {e}");
    }
    let c = CameraConfig { hfov_deg: f64::NAN, ..Default::default() };
    assert!(c.validate().unwrap_err().to_string().contains("camera.hfov_deg"));
    let ok = EnvConfig::from_json(r#"{"camera": {"enabled": true, "width_px": 64, "height_px": 32}}"#).unwrap();
    assert_eq!(ok.camera.frame_len(), 64 * 32);
    assert!(!EnvConfig::default().camera.enabled, "off by default");
}

#[test]
fn render_checks_its_buffer() {
    let w = World::new(two_way_road(50.0), vec![]).unwrap();
    let mut c = cam();
    let mut short = vec![0u8; 100];
    assert!(c.render(&w, Vec2::zeros(), 0.0, &mut short).unwrap_err().to_string().contains("12800"));
    let mut out = vec![0u8; 12800];
    assert!(c.render(&w, Vec2::new(f64::NAN, 0.0), 0.0, &mut out).is_err());
}

/// The raster holds `surface_at`'s answer at every cell centre not painted
/// with a mark.
fn raster_agrees_with_surface_at(map: &Map, r: &GroundRaster, samples: usize) {
    let (lo, hi) = map.bounds();
    let mut rng = crate::scene::tests::TestRng::new(3);
    let cell = r.cell_m();
    let (mut checked, mut wrong) = (0, 0);
    for _ in 0..samples {
        let p = Vec2::new(rng.range(lo.x, hi.x), rng.range(lo.y, hi.y));
        // Snap to the centre of the cell holding p.
        let (fx, fy) = r.to_cell(p);
        let c = p + Vec2::new(fx.floor() + 0.5 - fx, fy.floor() + 0.5 - fy) * cell;
        let got = r.class_at(c.x, c.y);
        if got == MARK {
            continue;
        }
        let want = match map.surface_at(&c) {
            Surface::Driving => ROAD,
            Surface::Sidewalk => SIDEWALK,
            Surface::OtherPaved => SemanticClass::Ground as u8,
            Surface::OffRoad => TERRAIN,
        };
        checked += 1;
        wrong += (got != want) as usize;
    }
    // Cell centres exactly on a lane edge could round either way; none
    // has been seen to.
    assert!(wrong * 10_000 <= checked, "{wrong} of {checked} cells differ");
}

#[test]
fn ground_raster_matches_the_map_on_the_built_in_towns() {
    for preset in crate::town::PRESETS {
        let w = World::town(preset, 0).unwrap();
        let r = w.ground_raster();
        assert_eq!(r.cell_m(), raster::BASE_CELL_M);
        raster_agrees_with_surface_at(&w.map, r, 200_000);
        eprintln!("{preset}: {r:?}");
    }
}

#[test]
fn a_raster_over_budget_coarsens_its_cells() {
    let w = World::town("compact", 0).unwrap();
    let full = w.ground_raster();
    // A tenth of the dense tiles the 0.1 m raster needs.
    let budget = full.memory_bytes() / 10;
    let r = GroundRaster::build_within(&w.map, budget);
    assert!(r.cell_m() >= 0.4 - 1e-12, "{r:?}");
    assert!(r.memory_bytes() <= budget + full.memory_bytes() / 50, "{r:?}");
    // Coarse cells still say the right thing away from edges: sample lane
    // centres of driving lanes.
    let mut n = 0;
    for l in w.map.driving_lanes().filter(|l| l.junction.is_none() && l.width_at(0.0) > 3.0) {
        let p = l.centerline.point_at(0.5 * l.length());
        assert!([ROAD, MARK].contains(&r.class_at(p.x, p.y)), "{p:?}");
        n += 1;
    }
    assert!(n > 10);
}

#[test]
fn ground_raster_fits_its_budget_on_the_carla_towns() {
    let dir = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/maps/carla"));
    if !dir.exists() {
        eprintln!("SKIPPED: {} is absent", dir.display());
        return;
    }
    for town in ["Town01", "Town05", "Town06"] {
        let t = std::time::Instant::now();
        let w = World::from_xodr(&dir.join(format!("{town}.xodr")), &Default::default()).unwrap();
        let r = w.ground_raster();
        eprintln!("{town}: {r:?} in {:.0} ms (with loading)", t.elapsed().as_secs_f64() * 1e3);
        assert!(r.memory_bytes() <= raster::MAX_DATA_BYTES + (16 << 20));
        assert_eq!(r.cell_m(), raster::BASE_CELL_M);
        raster_agrees_with_surface_at(&w.map, r, 100_000);
    }
}

fn batch_trace(threads: usize) -> (Vec<u8>, Vec<u8>, usize) {
    let world = Arc::new(World::town("compact", 0).unwrap());
    let mut cfg = EnvConfig::default();
    cfg.stage.d_min_m = 10.0;
    cfg.stage.d_max_m = 20.0;
    cfg.camera = CameraConfig { enabled: true, width_px: 48, height_px: 24, ..Default::default() };
    let mut b = BatchEnv::new(world, cfg, 6, threads, EpisodeSource::Sampled { base_seed: 3 }).unwrap();
    b.reset(None).unwrap();
    let mut acts = vec![0.0; 18];
    let (mut frames, mut terminal, mut ended) = (Vec::new(), Vec::new(), 0);
    frames.extend_from_slice(b.camera().unwrap());
    for _ in 0..150 {
        b.autopilot_actions(&Default::default(), &mut acts).unwrap();
        b.step(&acts).unwrap();
        frames.extend_from_slice(b.camera().unwrap());
        for i in 0..6 {
            if b.done()[i] != RUNNING {
                ended += 1;
                let (t, f) = (&b.terminal_camera().unwrap()[i * 1152..(i + 1) * 1152], &b.camera().unwrap()[i * 1152..(i + 1) * 1152]);
                terminal.extend_from_slice(t);
                assert_ne!(t, f, "a new episode starts elsewhere");
            }
        }
    }
    (frames, terminal, ended)
}

#[test]
fn batch_frames_are_identical_for_any_thread_count() {
    let a = batch_trace(1);
    let b = batch_trace(2);
    assert!(a.2 > 0, "some episodes ended");
    assert!(a.0.contains(&ROAD) && a.0.contains(&BUILDING));
    assert_eq!(a, b);
}

#[test]
fn batch_frames_match_a_standalone_render() {
    let world = Arc::new(World::town("compact", 0).unwrap());
    let mut cfg = EnvConfig::default();
    cfg.camera.enabled = true;
    let mut b = BatchEnv::new(world.clone(), cfg.clone(), 3, 1, EpisodeSource::Sampled { base_seed: 1 }).unwrap();
    b.reset(None).unwrap();
    let mut c = Camera::new(cfg.camera).unwrap();
    for i in 0..3 {
        let st = b.env(i).vehicle().state();
        let img = render(&mut c, &world, st.position.x, st.position.y, st.yaw_rad);
        assert_eq!(&b.camera().unwrap()[i * 12800..(i + 1) * 12800], &img[..]);
    }
}

fn traffic_trace(threads: usize) -> Vec<u8> {
    let world = Arc::new(World::town("compact", 0).unwrap());
    let mut cfg = EnvConfig::default();
    cfg.traffic.vehicles_per_km = 30.0;
    // Short routes, so that episodes end (at their goals: the autopilot
    // waits for the traffic) within the trace and terminal frames are drawn.
    cfg.stage.d_min_m = 20.0;
    cfg.stage.d_max_m = 40.0;
    cfg.camera = CameraConfig { enabled: true, width_px: 64, height_px: 32, ..Default::default() };
    let n = 4;
    let mut b = BatchEnv::new(world.clone(), cfg.clone(), n, threads, EpisodeSource::Sampled { base_seed: 2 }).unwrap();
    b.reset(None).unwrap();
    let mut c = Camera::new(cfg.camera).unwrap();
    let fl = cfg.camera.frame_len();
    let (mut frames, mut with_npcs, mut ended) = (Vec::new(), 0, 0);
    let mut acts = vec![0.0; 3 * n];
    let mut mine = vec![0u8; fl];
    for _ in 0..300 {
        b.autopilot_actions(&Default::default(), &mut acts).unwrap();
        b.step(&acts).unwrap();
        for i in 0..n {
            let st = b.env(i).vehicle().state();
            c.render_with_agents(&world, b.env(i).traffic().bodies(), st.position, st.yaw_rad, &mut mine).unwrap();
            let theirs = &b.camera().unwrap()[i * fl..(i + 1) * fl];
            assert_eq!(theirs, &mine[..], "env {i}: the batch draws the env's traffic");
            c.render(&world, st.position, st.yaw_rad, &mut mine).unwrap();
            with_npcs += (theirs != &mine[..]) as usize;
            if b.done()[i] != RUNNING {
                // The last frame drew the traffic as the episode left it.
                ended += 1;
                let [x, y, yaw] = b.terminal_pose(i);
                c.render_with_agents(&world, b.terminal_agents(i), Vec2::new(x, y), yaw, &mut mine).unwrap();
                assert_eq!(&b.terminal_camera().unwrap()[i * fl..(i + 1) * fl], &mine[..], "env {i}: terminal frame");
                assert!(!b.terminal_agents(i).is_empty());
            }
        }
        frames.extend_from_slice(b.camera().unwrap());
    }
    assert!(with_npcs > 50, "NPCs were in view in only {with_npcs} of 1200 frames");
    assert!(ended > 0, "some episodes ended");
    frames
}

#[test]
fn batch_frames_draw_the_traffic_for_any_thread_count() {
    assert_eq!(traffic_trace(1), traffic_trace(2));
}

#[test]
fn disabled_camera_is_an_error_and_costs_no_buffer() {
    let world = Arc::new(World::new(two_way_road(50.0), vec![]).unwrap());
    let mut cfg = EnvConfig::default();
    cfg.stage.d_min_m = 5.0;
    cfg.stage.d_max_m = 20.0;
    let b = BatchEnv::new(world, cfg, 2, 1, EpisodeSource::Sampled { base_seed: 1 }).unwrap();
    let e = b.camera().unwrap_err().to_string();
    assert!(e.contains("camera is disabled; set config camera.enabled = true"), "{e}");
    assert!(b.terminal_camera().is_err());
    assert_eq!(b.camera_shape(), None);
}

