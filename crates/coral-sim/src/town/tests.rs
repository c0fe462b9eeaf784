//! Invariants of generated towns, checked on the built [`Map`] for every
//! preset over a range of seeds.

use std::collections::BTreeSet;

use super::*;
use crate::geom::{cross, wrap_angle, Vec2};
use crate::map::{convex_contains, LaneHit, LaneType, Map, MarkType, Surface};
use crate::scene::{ObstacleClass, ObstacleShape};

/// Seeds for the cheap checks, and for the dense geometric ones.
const SEEDS: std::ops::Range<u64> = 0..20;
const FEW_SEEDS: std::ops::Range<u64> = 0..4;

fn town(preset: &str, seed: u64) -> (TownSpec, Map) {
    let t = generate(preset, seed).unwrap_or_else(|e| panic!("{preset} seed {seed}: {e}"));
    let map = Map::build(t.map.clone()).unwrap_or_else(|e| panic!("{preset} seed {seed}: {e}"));
    (t, map)
}

fn each_town(seeds: std::ops::Range<u64>, mut f: impl FnMut(&str, u64, &TownSpec, &Map)) {
    for preset in PRESETS {
        for seed in seeds.clone() {
            let (t, map) = town(preset, seed);
            f(preset, seed, &t, &map);
        }
    }
}

/// Distinct roads whose lanes enter junction `j` (through its connectors).
fn incoming_roads(map: &Map, j: u32) -> BTreeSet<i64> {
    map.lanes()
        .iter()
        .filter(|l| l.junction == Some(j))
        .flat_map(|l| l.predecessors.iter().map(|&p| map.lane(p).road_id))
        .collect()
}

#[test]
fn preset_table_matches_names() {
    let names: Vec<&str> = PRESET_TABLE.iter().map(|p| p.name).collect();
    assert_eq!(names, PRESETS);
    assert_eq!(DEFAULT_PRESET, PRESETS[0]);
    for p in PRESET_TABLE {
        assert!(p.columns >= 3 && p.rows >= 3, "{}", p.name);
        assert!(p.size_m[0] >= 400.0 && p.size_m[1] >= 400.0, "{}", p.name);
        let spacing = (p.size_m[0] / (p.columns - 1) as f64).min(p.size_m[1] / (p.rows - 1) as f64);
        assert!(p.jitter_m <= 0.1 * spacing, "{}: jitter {} for spacing {spacing}", p.name, p.jitter_m);
    }
}

#[test]
fn every_preset_builds_a_valid_town() {
    each_town(SEEDS, |preset, seed, t, map| {
        let ctx = format!("{preset} seed {seed}");
        let (lo, hi) = map.bounds();
        assert!(hi.x - lo.x >= 400.0 && hi.y - lo.y >= 400.0, "{ctx}: bounds {lo:?} {hi:?}");
        let counts = map.lane_counts();
        let count = |k: LaneType| counts.iter().find(|c| c.0 == k).unwrap().1;
        assert!(count(LaneType::Driving) > 0 && count(LaneType::Sidewalk) > 0, "{ctx}: {counts:?}");
        let degrees: Vec<usize> = (0..map.junctions().len() as u32).map(|j| incoming_roads(map, j).len()).collect();
        assert!(degrees.iter().any(|&d| d >= 4), "{ctx}: no 4-way junction");
        assert!(degrees.contains(&3), "{ctx}: no T-junction");
        assert!(degrees.iter().all(|&d| d >= 2), "{ctx}: dead end {degrees:?}");
        let signalized = degrees.iter().filter(|&&d| d >= 3).count();
        assert_eq!(map.controllers().len(), signalized, "{ctx}");
        let approaches: usize = degrees.iter().filter(|&&d| d >= 3).sum();
        assert_eq!(map.lights().len(), approaches, "{ctx}");
        assert!(!t.obstacles.is_empty(), "{ctx}");
        for class in [ObstacleClass::Building, ObstacleClass::Curb, ObstacleClass::Pole, ObstacleClass::Tree] {
            assert!(t.obstacles.iter().any(|o| o.class == class), "{ctx}: no {class:?}");
        }
        // Some roads are curved, and an arterial with 2 lanes per direction at 50 km/h exists.
        assert!(map.lanes().iter().any(|l| l.junction.is_none() && l.centerline.curvature_at(0.5 * l.length(), 3.0).abs() > 1e-3), "{ctx}: no curves");
        assert!(map.driving_lanes().any(|l| l.junction.is_none() && l.right.is_some() && (l.speed_limit_mps - 50.0 / 3.6).abs() < 1e-9), "{ctx}: no arterial");
    });
}

#[test]
fn lane_attributes_are_consistent() {
    each_town(FEW_SEEDS, |preset, seed, _, map| {
        let ctx = format!("{preset} seed {seed}");
        for l in map.lanes() {
            let c = format!("{ctx}: lane {} (road {}, lane {})", l.id, l.road_id, l.source_lane);
            let pts = l.centerline.points();
            let max_step = pts.windows(2).map(|w| (w[1] - w[0]).norm()).fold(0.0, f64::max);
            assert!(max_step <= 2.0 + 1e-9, "{c}: vertex spacing {max_step}");
            assert!(l.widths.iter().all(|&w| (1.9..=3.61).contains(&w)), "{c}: widths {:?}", l.widths);
            if l.kind != LaneType::Driving {
                assert!(l.junction.is_none() && l.successors.is_empty(), "{c}");
                continue;
            }
            assert!(!l.successors.is_empty(), "{c}: dead end");
            let kmh = l.speed_limit_mps * 3.6;
            assert!((kmh - 30.0).abs() < 1e-9 || (kmh - 50.0).abs() < 1e-9, "{c}: {kmh} km/h");
            if l.junction.is_some() {
                assert_eq!((l.left_mark, l.right_mark), (MarkType::None, MarkType::None), "{c}");
                assert!(l.left.is_none() && l.right.is_none() && l.opposite.is_none(), "{c}");
                continue;
            }
            match l.left {
                Some(n) => {
                    assert_eq!(map.lane(n).right, Some(l.id), "{c}");
                    assert_eq!(l.left_mark, MarkType::Broken, "{c}");
                    assert!(l.opposite.is_none(), "{c}");
                }
                None => {
                    let o = l.opposite.unwrap_or_else(|| panic!("{c}: innermost lane without opposite"));
                    assert_eq!(map.lane(o).opposite, Some(l.id), "{c}");
                    assert_eq!(map.lane(o).road_id, l.road_id, "{c}");
                    assert_eq!(l.left_mark, MarkType::DoubleSolid, "{c}");
                    // The opposite lane runs the other way and lies on the left.
                    let q = map.lane(o).frame(&l.centerline.point_at(0.5 * l.length()));
                    assert!((q.t - l.width_at(0.0)).abs() < 0.2, "{c}: opposite at t = {}", q.t);
                }
            }
            match l.right {
                Some(n) => assert_eq!((map.lane(n).left, l.right_mark), (Some(l.id), MarkType::Broken), "{c}"),
                None => assert_eq!(l.right_mark, MarkType::Solid, "{c}"),
            }
        }
    });
}

#[test]
fn lane_graph_is_connected() {
    let mut worst = 1.0f64;
    each_town(FEW_SEEDS, |preset, seed, _, map| {
        let driving: Vec<u32> = map.driving_lanes().map(|l| l.id).collect();
        for &start in &driving {
            let seen = map.reachable_from(start);
            let frac = driving.iter().filter(|&&l| seen[l as usize]).count() as f64 / driving.len() as f64;
            worst = worst.min(frac);
            assert!(frac >= 0.95, "{preset} seed {seed}: lane {start} reaches {:.1} %", 100.0 * frac);
        }
    });
    println!("least reachable fraction: {worst}");
}

#[test]
fn successor_links_are_contiguous() {
    let mut worst_gap = 0.0f64;
    let mut worst_turn = 0.0f64;
    each_town(SEEDS, |preset, seed, _, map| {
        for l in map.lanes() {
            let end = l.centerline.last();
            let h_end = l.centerline.heading_at(l.length());
            for &s in &l.successors {
                let n = map.lane(s);
                let gap = (n.centerline.first() - end).norm();
                let turn = wrap_angle(n.centerline.heading_at(0.0) - h_end).abs().to_degrees();
                worst_gap = worst_gap.max(gap);
                worst_turn = worst_turn.max(turn);
                assert!(gap < 0.05, "{preset} seed {seed}: lane {} -> {s} gap {gap}", l.id);
                assert!(turn < 5.0, "{preset} seed {seed}: lane {} -> {s} heading jump {turn} deg", l.id);
                assert!((n.width_at(0.0) - l.width_at(l.length())).abs() < 1e-9, "{preset} seed {seed}: width step");
            }
        }
    });
    println!("worst gap {worst_gap} m, worst heading jump {worst_turn} deg");
}

#[test]
fn junctions_and_lights_are_well_formed() {
    each_town(SEEDS, |preset, seed, _, map| {
        let ctx = format!("{preset} seed {seed}");
        for j in map.junctions() {
            let o = &j.outline;
            let n = o.len();
            assert!(n >= 3, "{ctx}: junction {}", j.id);
            for i in 0..n {
                let turn = cross(&(o[(i + 1) % n] - o[i]), &(o[(i + 2) % n] - o[(i + 1) % n]));
                assert!(turn > 0.0, "{ctx}: junction {} outline not convex CCW", j.id);
            }
            // The outline holds its connectors, which start and end on its
            // boundary (at the road ends).
            for l in map.lanes().iter().filter(|l| l.junction == Some(j.id)) {
                for p in [l.centerline.first(), l.centerline.last()] {
                    let d = (0..n).map(|i| dist_to_segment(&p, &o[i], &o[(i + 1) % n])).fold(f64::INFINITY, f64::min);
                    assert!(d < 1e-6, "{ctx}: connector {} end {d} m off the outline of junction {} ({} roads) {:?} at {p:?}", l.id, j.id, incoming_roads(map, j.id).len(), o);
                }
                for (s, _) in l.centerline.resample(0.25) {
                    for t in [-0.499, 0.0, 0.499] {
                        let p = l.centerline.frame_to_world(s, t * l.width_at(s));
                        let d = (0..n).map(|i| dist_to_segment(&p, &o[i], &o[(i + 1) % n])).fold(f64::INFINITY, f64::min);
                        assert!(convex_contains(o, &p) || d < 1e-6, "{ctx}: connector {} leaves its junction at {p:?}", l.id);
                    }
                }
            }
        }
        for c in map.controllers() {
            assert_eq!(c.timing.green_s, 10.0);
            assert_eq!(c.timing.yellow_s, 3.0);
            assert_eq!(c.group_offsets_s, vec![0.0, 13.0], "{ctx}");
        }
        // Two signal groups per controller: at a 4-way two approaches each,
        // at a T the through road (two approaches) against the stem. The
        // approaches of one group come from roughly opposite directions.
        for c in map.controllers() {
            let lights: Vec<_> = map.lights().iter().filter(|l| l.controller == c.id).collect();
            let mut sizes: Vec<usize> = (0..2).map(|g| lights.iter().filter(|l| l.group == g).count()).collect();
            sizes.sort();
            assert!(sizes == [1, 2] || sizes == [2, 2], "{ctx}: controller {} group sizes {sizes:?}", c.id);
            let heading = |l: &crate::map::TrafficLight| {
                let lane = map.lane(l.stop_lines[0].lane);
                lane.centerline.heading_at(lane.length())
            };
            for a in &lights {
                assert!(!a.stop_lines.is_empty());
                // Beside the stop line, at the road's right edge.
                let lane = map.lane(a.stop_lines[0].lane);
                let q = lane.frame(&a.position);
                assert!((q.s - lane.length()).abs() < 0.1 && q.t < 0.0, "{ctx}: light {} at {q:?}", a.id);
                for b in lights.iter().filter(|b| b.group == a.group && b.id != a.id) {
                    let diff = wrap_angle(heading(a) - heading(b)).abs().to_degrees();
                    assert!(diff > 90.0, "{ctx}: lights {} and {} share a group {diff} deg apart", a.id, b.id);
                }
            }
        }
        let mut governed = BTreeSet::new();
        for light in map.lights() {
            for sl in &light.stop_lines {
                let lane = map.lane(sl.lane);
                assert!(lane.kind == LaneType::Driving && lane.junction.is_none(), "{ctx}");
                assert!((sl.s - lane.length()).abs() < 1e-9 && sl.trigger_length_m == 6.0, "{ctx}");
                assert!(lane.successors.iter().all(|&s| map.lane(s).junction.is_some()), "{ctx}");
                assert!(governed.insert(sl.lane), "{ctx}: lane {} has two stop lines", sl.lane);
            }
        }
        // Every lane entering a signalized junction has a stop line.
        for l in map.driving_lanes().filter(|l| l.junction.is_none()) {
            let j = map.lane(l.successors[0]).junction.unwrap();
            assert_eq!(governed.contains(&l.id), incoming_roads(map, j).len() >= 3, "{ctx}: lane {}", l.id);
        }
    });
}

fn dist_to_segment(p: &Vec2, a: &Vec2, b: &Vec2) -> f64 {
    let d = b - a;
    let u = ((p - a).dot(&d) / d.norm_squared()).clamp(0.0, 1.0);
    (p - (a + d * u)).norm()
}

/// Points covering a shape: its boundary every 0.1 m and its interior on a
/// grid of `interior_m`.
fn shape_points(shape: &ObstacleShape, interior_m: f64) -> Vec<Vec2> {
    let mut pts = Vec::new();
    match shape {
        ObstacleShape::Circle { center, radius_m } => {
            let c = Vec2::new(center[0], center[1]);
            pts.push(c);
            for ring in [0.5, 1.0] {
                for k in 0..32 {
                    let a = k as f64 / 32.0 * std::f64::consts::TAU;
                    pts.push(c + Vec2::new(a.cos(), a.sin()) * (ring * radius_m));
                }
            }
        }
        ObstacleShape::Box { center, half_length_m, half_width_m, yaw_rad } => {
            let (c, u, v) = box_frame(center, *yaw_rad);
            let (hl, hw) = (*half_length_m, *half_width_m);
            let steps = |h: f64, d: f64| ((2.0 * h / d).ceil() as usize).max(1);
            let (nl, nw) = (steps(hl, interior_m), steps(hw, interior_m));
            for i in 0..=nl {
                for k in 0..=nw {
                    pts.push(c + u * (-hl + 2.0 * hl * i as f64 / nl as f64) + v * (-hw + 2.0 * hw * k as f64 / nw as f64));
                }
            }
            pts.extend(box_ring(shape, 0.0));
        }
        ObstacleShape::Polygon { points } => pts.extend(points.iter().map(|p| Vec2::new(p[0], p[1]))),
    }
    pts
}

fn box_frame(center: &[f64; 2], yaw: f64) -> (Vec2, Vec2, Vec2) {
    (Vec2::new(center[0], center[1]), Vec2::new(yaw.cos(), yaw.sin()), Vec2::new(-yaw.sin(), yaw.cos()))
}

/// Points every ~0.1 m at distance `grow` outside a box (its boundary when
/// `grow` is 0): the sides pushed out, and arcs around the corners.
fn box_ring(shape: &ObstacleShape, grow: f64) -> Vec<Vec2> {
    let ObstacleShape::Box { center, half_length_m: hl, half_width_m: hw, yaw_rad } = shape else { return Vec::new() };
    let (c, u, v) = box_frame(center, *yaw_rad);
    let mut pts = Vec::new();
    let corners = [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)];
    for (i, &(sx, sy)) in corners.iter().enumerate() {
        let corner = c + u * (sx * hl) + v * (sy * hw);
        let (nx, ny) = corners[(i + 1) % 4];
        let next = c + u * (nx * hl) + v * (ny * hw);
        // The side from this corner to the next, pushed out along its normal.
        let normal = if sx == nx { u * sx } else { v * sy };
        let n = ((next - corner).norm() / 0.1).ceil().max(1.0) as usize;
        for k in 0..=n {
            pts.push(corner + (next - corner) * (k as f64 / n as f64) + normal * grow);
        }
        let a0 = (u * sx).y.atan2((u * sx).x);
        for k in 0..=8 {
            let a = a0 + (k as f64 / 8.0) * std::f64::consts::FRAC_PI_2 * sx * sy;
            pts.push(corner + Vec2::new(a.cos(), a.sin()) * grow);
        }
    }
    pts
}

#[test]
fn obstacles_stay_off_the_driving_surface() {
    each_town(FEW_SEEDS, |preset, seed, t, map| {
        for (i, o) in t.obstacles.iter().enumerate() {
            let ctx = format!("{preset} seed {seed}: obstacle {i} {o:?}");
            for p in shape_points(&o.shape, 1.0) {
                let surface = map.surface_at(&p);
                assert_ne!(surface, Surface::Driving, "{ctx} at {p:?}");
                assert!(map.junction_at(&p).is_none(), "{ctx} at {p:?}");
                if o.class == ObstacleClass::Building {
                    assert_eq!(surface, Surface::OffRoad, "{ctx} at {p:?}");
                }
            }
            if o.class == ObstacleClass::Building {
                // Set back >= 1.5 m from every lane, sidewalks included.
                for p in box_ring(&o.shape, 1.49) {
                    assert_eq!(map.surface_at(&p), Surface::OffRoad, "{ctx}: set-back at {p:?}");
                }
            }
        }
    });
}

#[test]
fn driving_lanes_of_different_roads_do_not_overlap() {
    let mut hits = Vec::<LaneHit>::new();
    each_town(FEW_SEEDS, |preset, seed, _, map| {
        for l in map.driving_lanes().filter(|l| l.junction.is_none()) {
            let len = l.length();
            let n = (len / 0.5).ceil() as usize;
            for k in 0..=n {
                let s = len * k as f64 / n as f64;
                if s < 0.5 || s > len - 0.5 {
                    continue;
                }
                for t in [-0.45, 0.0, 0.45] {
                    let p = l.centerline.frame_to_world(s, t * l.width_at(s));
                    hits.clear();
                    map.lanes_at(&p, &mut hits);
                    for h in &hits {
                        let o = map.lane(h.lane);
                        assert!(
                            o.kind != LaneType::Driving || o.road_id == l.road_id,
                            "{preset} seed {seed}: lane {} (road {}) overlaps lane {} (road {}) at {p:?}",
                            l.id, l.road_id, o.id, o.road_id
                        );
                    }
                }
            }
        }
    });
}

#[test]
fn sidewalks_do_not_overlap_driving_lanes() {
    let mut hits = Vec::<LaneHit>::new();
    each_town(FEW_SEEDS, |preset, seed, _, map| {
        for l in map.lanes().iter().filter(|l| l.kind == LaneType::Sidewalk) {
            let len = l.length();
            let n = (len / 0.5).ceil() as usize;
            for k in 0..=n {
                let s = len * k as f64 / n as f64;
                // Inside the sidewalk, short of the curb it shares with the road.
                for t in [-0.45, 0.0, 0.45] {
                    let p = l.centerline.frame_to_world(s, t * l.width_at(s));
                    assert!(map.junction_at(&p).is_none(), "{preset} seed {seed}: sidewalk {} in a junction at {p:?}", l.id);
                    hits.clear();
                    map.lanes_at(&p, &mut hits);
                    for h in &hits {
                        let o = map.lane(h.lane);
                        assert!(o.kind != LaneType::Driving, "{preset} seed {seed}: sidewalk {} overlaps lane {} at {p:?}", l.id, o.id);
                    }
                }
            }
        }
    });
}

#[test]
fn generation_is_deterministic() {
    for preset in PRESETS {
        let a = generate(preset, 7).unwrap();
        let b = generate(preset, 7).unwrap();
        assert_eq!(format!("{a:?}"), format!("{b:?}"), "{preset}");
        let c = generate(preset, 8).unwrap();
        assert_ne!(format!("{:?}", a.map), format!("{:?}", c.map), "{preset}");
        assert_ne!(a.obstacles, c.obstacles, "{preset}");
    }
    // Presets differ even for the same seed.
    assert_ne!(format!("{:?}", generate("grid", 1).unwrap().map.lanes), format!("{:?}", generate("compact", 1).unwrap().map.lanes));
}

#[test]
fn unknown_preset_is_a_config_error() {
    let e = generate("townzz", 0).unwrap_err();
    match &e {
        SimError::Config { field, value, reason } => {
            assert_eq!(field, "preset");
            assert_eq!(value, "townzz");
            for name in PRESETS {
                assert!(reason.contains(name), "{reason}");
            }
        }
        other => panic!("wrong error {other:?}"),
    }
    assert!(e.to_string().contains("townzz"));
}

/// Time to generate each preset (run with `--ignored --nocapture`, in the
/// optimized test profile).
#[test]
#[ignore]
fn generation_time() {
    for preset in PRESETS {
        let n = 10;
        let t0 = std::time::Instant::now();
        let mut lanes = 0;
        for seed in 0..n {
            lanes += generate(preset, seed).unwrap().map.lanes.len();
        }
        let ms = t0.elapsed().as_secs_f64() * 1e3 / n as f64;
        println!("{preset}: {ms:.1} ms per town ({} lanes on average)", lanes / n as usize);
    }
}

/// Prints a summary of each preset and writes a top-down picture of it to
/// `target/town-<preset>.ppm` (0.5 m per pixel). Run with `--ignored`.
#[test]
#[ignore]
fn render_presets() {
    for preset in PRESETS {
        let (t, map) = town(preset, 0);
        let counts = map.lane_counts();
        let degrees: Vec<usize> = (0..map.junctions().len() as u32).map(|j| incoming_roads(&map, j).len()).collect();
        let (lo, hi) = map.bounds();
        let connectors = map.lanes().iter().filter(|l| l.junction.is_some()).count();
        let by_class = |c| t.obstacles.iter().filter(|o| o.class == c).count();
        println!(
            "{preset}: {:.0} x {:.0} m, lanes {counts:?} ({connectors} connectors), junctions {} (4-way {}, T {}, bends {}), controllers {}, lights {}, obstacles {} (buildings {}, curbs {}, poles {}, trees {})",
            hi.x - lo.x, hi.y - lo.y, degrees.len(),
            degrees.iter().filter(|&&d| d >= 4).count(), degrees.iter().filter(|&&d| d == 3).count(), degrees.iter().filter(|&&d| d == 2).count(),
            map.controllers().len(), map.lights().len(), t.obstacles.len(),
            by_class(ObstacleClass::Building), by_class(ObstacleClass::Curb), by_class(ObstacleClass::Pole), by_class(ObstacleClass::Tree),
        );
        let px = 0.5;
        let (w, h) = (((hi.x - lo.x) / px) as usize + 80, ((hi.y - lo.y) / px) as usize + 80);
        let origin = lo - Vec2::new(40.0 * px, 40.0 * px);
        let mut img = vec![[70u8, 90, 60]; w * h];
        let pixel = |p: &Vec2| {
            let (x, y) = (((p.x - origin.x) / px) as isize, ((p.y - origin.y) / px) as isize);
            (x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h).then(|| (h - 1 - y as usize) * w + x as usize)
        };
        for y in 0..h {
            for x in 0..w {
                let p = origin + Vec2::new((x as f64 + 0.5) * px, ((h - 1 - y) as f64 + 0.5) * px);
                img[y * w + x] = match (map.junction_at(&p).is_some(), map.surface_at(&p)) {
                    (true, _) => [95, 95, 110],
                    (_, Surface::Driving) => [60, 60, 60],
                    (_, Surface::Sidewalk) => [170, 170, 160],
                    _ => img[y * w + x],
                };
            }
        }
        for o in &t.obstacles {
            let color = match o.class {
                ObstacleClass::Building => [150, 90, 60],
                ObstacleClass::Tree => [20, 160, 20],
                ObstacleClass::Pole => [255, 255, 0],
                ObstacleClass::Curb => [230, 230, 230],
                _ => [255, 0, 255],
            };
            for p in shape_points(&o.shape, 0.5) {
                if let Some(i) = pixel(&p) {
                    img[i] = color;
                }
            }
        }
        for l in map.driving_lanes() {
            let color = if l.junction.is_some() { [80, 140, 255] } else { [255, 255, 255] };
            for (_, p) in l.centerline.resample(0.25) {
                if let Some(i) = pixel(&p) {
                    img[i] = color;
                }
            }
            // A dot near the end shows the direction of travel.
            if let Some(i) = pixel(&l.centerline.point_at(l.length() - 1.0)) {
                img[i] = [255, 128, 0];
            }
        }
        for light in map.lights() {
            if let Some(i) = pixel(&light.position) {
                img[i] = [255, 0, 0];
            }
        }
        let mut ppm = format!("P6 {w} {h} 255\n").into_bytes();
        ppm.extend(img.iter().flatten());
        let path = format!("{}/../../target/town-{preset}.ppm", env!("CARGO_MANIFEST_DIR"));
        std::fs::write(&path, ppm).unwrap();
    }
}
