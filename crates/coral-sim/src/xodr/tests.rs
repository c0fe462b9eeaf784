//! Tests of the OpenDRIVE loader: hand-written maps, malformed input, and
//! the shared CARLA towns (skipped when `../shared/maps/carla` is absent).

use std::f64::consts::PI;
use std::path::Path;

use super::*;
use crate::geom::Vec2;
use crate::map::{convex_contains, LaneId, LaneSpec, MarkType, Surface};
use crate::scene::{ObstacleShape, Scene};

pub(crate) const CARLA_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/maps/carla");
const TOWNS: [&str; 5] = ["Town01", "Town02", "Town05", "Town06", "Town07"];

fn bare() -> XodrOptions {
    XodrOptions { synthesize_scene: false, derive_sidewalks: false, ..XodrOptions::default() }
}

fn doc(body: &str) -> String {
    format!("<?xml version=\"1.0\" standalone=\"yes\"?>\n<OpenDRIVE>\n<header revMajor=\"1\" revMinor=\"4\" name=\"t\"/>\n{body}</OpenDRIVE>\n")
}

fn lane(id: i32, kind: &str, width: f64, mark: &str, link: &str) -> String {
    format!(
        "<lane id=\"{id}\" type=\"{kind}\" level=\"false\"><link>{link}</link>\
         <width sOffset=\"0\" a=\"{width}\" b=\"0\" c=\"0\" d=\"0\"/>\
         <roadMark sOffset=\"0\" type=\"{mark}\" weight=\"standard\" color=\"white\" width=\"0.15\"/></lane>\n"
    )
}

fn center(mark: &str) -> String {
    format!("<center><lane id=\"0\" type=\"none\" level=\"false\"><roadMark sOffset=\"0\" type=\"{mark}\"/></lane></center>\n")
}

fn line_geom(x: f64, y: f64, hdg: f64, len: f64) -> String {
    format!("<geometry s=\"0\" x=\"{x}\" y=\"{y}\" hdg=\"{hdg}\" length=\"{len}\"><line/></geometry>")
}

fn road(id: &str, len: f64, junction: &str, link: &str, plan: &str, lanes: &str) -> String {
    format!(
        "<road name=\"r{id}\" length=\"{len}\" id=\"{id}\" junction=\"{junction}\">\n<link>{link}</link>\n\
         <type s=\"0\" type=\"town\"><speed max=\"40\" unit=\"km/h\"/></type>\n\
         <planView>{plan}</planView>\n<lanes>{lanes}</lanes>\n</road>\n"
    )
}

/// A 100 m straight two-way road along +x: driving lanes -1 / 1 (3.5 m),
/// sidewalks -2 / 2 (2 m); centre mark `solid broken`.
fn straight_road() -> String {
    let sec = format!(
        "<laneSection s=\"0\"><left>{}{}</left>{}<right>{}{}</right></laneSection>",
        lane(2, "sidewalk", 2.0, "none", ""),
        lane(1, "driving", 3.5, "solid", ""),
        center("solid broken"),
        lane(-1, "driving", 3.5, "solid", ""),
        lane(-2, "sidewalk", 2.0, "none", ""),
    );
    doc(&road("1", 100.0, "-1", "", &line_geom(0.0, 0.0, 0.0, 100.0), &sec))
}

fn find(spec: &MapSpec, road: i64, lane: i32) -> (LaneId, &LaneSpec) {
    let i = spec.lanes.iter().position(|l| l.road_id == road && l.source_lane == lane).unwrap_or_else(|| panic!("no lane {lane} on road {road}"));
    (i as LaneId, &spec.lanes[i])
}

fn close(a: Vec2, b: Vec2, tol: f64) -> bool {
    (a - b).norm() <= tol
}

#[test]
fn straight_two_way_road() {
    let m = load_str(&straight_road(), "straight", &bare()).unwrap();
    let s = &m.map;
    assert_eq!(s.name, "straight");
    assert_eq!(s.lanes.len(), 4);
    let (ir, r) = find(s, 1, -1);
    let (il, l) = find(s, 1, 1);
    // Right lane follows the reference line, left lane runs against it.
    assert!(close(r.centerline[0], Vec2::new(0.0, -1.75), 1e-9));
    assert!(close(*r.centerline.last().unwrap(), Vec2::new(100.0, -1.75), 1e-9));
    assert!(close(l.centerline[0], Vec2::new(100.0, 1.75), 1e-9));
    assert!(close(*l.centerline.last().unwrap(), Vec2::new(0.0, 1.75), 1e-9));
    for w in r.centerline.windows(2) {
        assert!((w[1] - w[0]).norm() <= 2.0 + 1e-9, "straight lanes are sampled at most every 2 m");
    }
    assert!(r.widths.iter().all(|&w| (w - 3.5).abs() < 1e-12));
    let (_, sw) = find(s, 1, -2);
    assert!((sw.centerline[0].y + 4.5).abs() < 1e-9 && sw.kind == LaneType::Sidewalk);
    // Graph facts.
    assert_eq!(r.opposite, Some(il));
    assert_eq!(l.opposite, Some(ir));
    assert_eq!((r.left, r.right, l.left, l.right), (None, None, None, None));
    assert!(r.junction.is_none() && r.successors.is_empty());
    // Marks: own outer mark on the driver's right; the centre `solid broken`
    // (left line solid, right line broken along +s) seen from each side.
    assert_eq!(r.right_mark, MarkType::Solid);
    assert_eq!(r.left_mark, MarkType::BrokenSolid);
    assert_eq!(l.right_mark, MarkType::Solid);
    assert_eq!(l.left_mark, MarkType::SolidBroken);
    assert!((r.speed_limit_mps - 40.0 / 3.6).abs() < 1e-9);
    let map = Map::build(m.map.clone()).unwrap();
    assert_eq!(map.surface_at(&Vec2::new(50.0, -1.0)), Surface::Driving);
    assert_eq!(map.surface_at(&Vec2::new(50.0, 4.0)), Surface::Sidewalk);
    assert_eq!(map.surface_at(&Vec2::new(50.0, 6.0)), Surface::OffRoad);
    assert_eq!(m.stats.roads, 1);
    assert_eq!(m.stats.lights, 0);
}

#[test]
fn lane_offset_and_width_polynomials() {
    // laneOffset 0.5 + 0.01 s; lane -1 width 3 + 0.02 s; lane -2 cubic;
    // lane 1 width 2.
    let sec = format!(
        "<laneSection s=\"0\"><left>{}</left>{}<right>{}\
         <lane id=\"-2\" type=\"shoulder\"><width sOffset=\"0\" a=\"1\" b=\"0\" c=\"0\" d=\"0.00001\"/></lane></right></laneSection>",
        lane(1, "driving", 2.0, "solid", ""),
        center("broken"),
        "<lane id=\"-1\" type=\"driving\"><width sOffset=\"0\" a=\"3\" b=\"0.02\"/><roadMark sOffset=\"0\" type=\"broken\"/></lane>",
    );
    let body = format!("<laneOffset s=\"0\" a=\"0.5\" b=\"0.01\" c=\"0\" d=\"0\"/>{sec}");
    let m = load_str(&doc(&road("7", 60.0, "-1", "", &line_geom(0.0, 0.0, 0.0, 60.0), &body)), "poly", &bare()).unwrap();
    let off = |s: f64| 0.5 + 0.01 * s;
    let w1 = |s: f64| 3.0 + 0.02 * s;
    let w2 = |s: f64| 1.0 + 0.00001 * s * s * s;
    let (_, r1) = find(&m.map, 7, -1);
    for (p, w) in r1.centerline.iter().zip(&r1.widths) {
        assert!((p.y - (off(p.x) - 0.5 * w1(p.x))).abs() < 1e-9, "lane -1 at x = {}", p.x);
        assert!((w - w1(p.x)).abs() < 1e-9);
    }
    let (_, r2) = find(&m.map, 7, -2);
    // A cubic width is sampled every metre of reference line.
    assert!(r2.centerline.windows(2).all(|w| (w[1].x - w[0].x).abs() <= 1.0 + 1e-9));
    for (p, w) in r2.centerline.iter().zip(&r2.widths) {
        assert!((p.y - (off(p.x) - w1(p.x) - 0.5 * w2(p.x))).abs() < 1e-9);
        assert!((w - w2(p.x)).abs() < 1e-9);
    }
    let (_, l1) = find(&m.map, 7, 1);
    assert!(l1.centerline[0].x > l1.centerline.last().unwrap().x, "left lane reversed");
    for p in &l1.centerline {
        assert!((p.y - (off(p.x) + 1.0)).abs() < 1e-9);
    }
}

#[test]
fn arc_road_lanes_are_concentric() {
    // Quarter circle of radius 50 turning left from the origin.
    let r = 50.0;
    let len = r * PI / 2.0;
    let plan = format!("<geometry s=\"0\" x=\"0\" y=\"0\" hdg=\"0\" length=\"{len}\"><arc curvature=\"{}\"/></geometry>", 1.0 / r);
    let sec = format!(
        "<laneSection s=\"0\"><left>{}</left>{}<right>{}</right></laneSection>",
        lane(1, "driving", 3.5, "solid", ""),
        center("solid"),
        lane(-1, "driving", 3.5, "solid", "")
    );
    let m = load_str(&doc(&road("3", len, "-1", "", &plan, &sec)), "arc", &bare()).unwrap();
    let c = Vec2::new(0.0, r);
    let (_, rl) = find(&m.map, 3, -1);
    let (_, ll) = find(&m.map, 3, 1);
    for p in &rl.centerline {
        assert!(((p - c).norm() - (r + 1.75)).abs() < 1e-9);
    }
    for p in &ll.centerline {
        assert!(((p - c).norm() - (r - 1.75)).abs() < 1e-9);
    }
    assert!(close(rl.centerline[0], Vec2::new(0.0, -1.75), 1e-9));
    assert!(close(*rl.centerline.last().unwrap(), Vec2::new(r + 1.75, r), 1e-9));
    assert!(close(ll.centerline[0], Vec2::new(r - 1.75, r), 1e-9), "left lane starts at the arc's end");
    // Curves are sampled about every metre of reference line.
    for w in rl.centerline.windows(2) {
        assert!((w[1] - w[0]).norm() <= 1.0 * (r + 1.75) / r + 1e-9);
    }
}

#[test]
fn spiral_and_param_poly3_roads_match_their_reference_lines() {
    // A road of a spiral then a paramPoly3 (arcLength) then a poly3; lane -1
    // must lie 1.75 m right of the reference line at every vertex.
    let sp = geometry::Geometry::spiral(0.0, 0.0, 0.0, 0.0, 30.0, 0.0, 0.04);
    let (x1, y1, h1) = sp.pose(30.0);
    let pp = geometry::Geometry::param_poly3(30.0, x1, y1, h1, 20.0, [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.002, 0.0], false);
    let (x2, y2, h2) = pp.pose(20.0);
    let plan = format!(
        "<geometry s=\"0\" x=\"0\" y=\"0\" hdg=\"0\" length=\"30\"><spiral curvStart=\"0\" curvEnd=\"0.04\"/></geometry>\
         <geometry s=\"30\" x=\"{x1}\" y=\"{y1}\" hdg=\"{h1}\" length=\"20\"><paramPoly3 aU=\"0\" bU=\"1\" cU=\"0\" dU=\"0\" aV=\"0\" bV=\"0\" cV=\"0.002\" dV=\"0\" pRange=\"arcLength\"/></geometry>\
         <geometry s=\"50\" x=\"{x2}\" y=\"{y2}\" hdg=\"{h2}\" length=\"20\"><poly3 a=\"0\" b=\"0\" c=\"0.001\" d=\"0\"/></geometry>"
    );
    let sec = format!("<laneSection s=\"0\">{}<right>{}</right></laneSection>", center("none"), lane(-1, "driving", 3.5, "solid", ""));
    let xml = doc(&road("5", 70.0, "-1", "", &plan, &sec));
    let m = load_str(&xml, "curvy", &bare()).unwrap();
    let raw = parse::parse("curvy", &xml).unwrap();
    let rl = &raw.roads[0].refline;
    let (_, l) = find(&m.map, 5, -1);
    assert!(l.centerline.len() > 60);
    for p in &l.centerline {
        // Find the reference s of this vertex by dense search, then check
        // the offset.
        let mut best = (f64::INFINITY, 0.0);
        for k in 0..=7000 {
            let s = k as f64 * 0.01;
            let (x, y, h) = rl.pose(s);
            let q = Vec2::new(x + h.sin() * 1.75, y - h.cos() * 1.75);
            let d = (q - p).norm();
            if d < best.0 {
                best = (d, s);
            }
        }
        assert!(best.0 < 0.01, "vertex {p:?} is {} m off the offset reference line", best.0);
    }
    // The reference line is continuous across the records.
    for s in [30.0, 50.0] {
        let a = rl.pose(s - 1e-7);
        let b = rl.pose(s);
        assert!((a.0 - b.0).hypot(a.1 - b.1) < 1e-5 && (a.2 - b.2).abs() < 1e-5);
    }
}

#[test]
fn neighbours_and_sections() {
    // Three right lanes, two left lanes; a second section at s = 40 where
    // lane -3 has closed, with a 2 cm section in between that is folded.
    let links = |p: i32, s: i32| format!("<predecessor id=\"{p}\"/><successor id=\"{s}\"/>");
    let sec0 = format!(
        "<laneSection s=\"0\"><left>{}{}</left>{}<right>{}{}\
         <lane id=\"-3\" type=\"driving\"><width sOffset=\"0\" a=\"3.5\" b=\"-0.0875\"/><roadMark sOffset=\"0\" type=\"solid\"/></lane></right></laneSection>",
        lane(1, "driving", 3.5, "broken", &links(1, 1)),
        lane(2, "driving", 3.5, "solid", &links(2, 2)),
        center("solid solid"),
        lane(-1, "driving", 3.5, "broken", &links(-1, -1)),
        lane(-2, "driving", 3.5, "broken", &links(-2, -2)),
    );
    let sec_tiny = format!(
        "<laneSection s=\"40\"><left>{}{}</left>{}<right>{}{}</right></laneSection>",
        lane(1, "driving", 3.5, "broken", &links(1, 1)),
        lane(2, "driving", 3.5, "solid", &links(2, 2)),
        center("solid solid"),
        lane(-1, "driving", 3.5, "broken", &links(-1, -1)),
        lane(-2, "driving", 3.5, "solid", &links(-2, -2)),
    );
    let sec1 = format!(
        "<laneSection s=\"40.02\"><left>{}{}</left>{}<right>{}{}</right></laneSection>",
        lane(1, "driving", 3.5, "broken", &links(1, 1)),
        lane(2, "driving", 3.5, "solid", &links(2, 2)),
        center("solid solid"),
        lane(-1, "driving", 3.5, "broken", &links(-1, -1)),
        lane(-2, "driving", 3.5, "solid", &links(-2, -2)),
    );
    let xml = doc(&road("9", 100.0, "-1", "", &line_geom(0.0, 0.0, 0.0, 100.0), &format!("{sec0}{sec_tiny}{sec1}")));
    let m = load_str(&xml, "multi", &bare()).unwrap();
    assert_eq!(m.stats.folded_sections, 1);
    // Lanes -1, -2, 1, 2 each chain through all sections; -3 ends at 40 m.
    assert_eq!(m.map.lanes.len(), 5);
    let (i1, r1) = find(&m.map, 9, -1);
    let (i2, r2) = find(&m.map, 9, -2);
    let (i3, r3) = find(&m.map, 9, -3);
    let (il1, l1) = find(&m.map, 9, 1);
    let (il2, l2) = find(&m.map, 9, 2);
    assert!(close(*r1.centerline.last().unwrap(), Vec2::new(100.0, -1.75), 1e-9));
    // Lane -3 closes at 40 m; the folded 2 cm section extends it to 40.02.
    assert!((r3.centerline.last().unwrap().x - 40.02).abs() < 1e-9);
    assert!(*r3.widths.last().unwrap() >= lanes::MIN_WIDTH_M && *r3.widths.last().unwrap() < 0.02, "closing lane clamps to the minimum");
    assert!(r3.successors.is_empty());
    assert_eq!((r1.left, r1.right, r1.opposite), (None, Some(i2), Some(il1)));
    assert_eq!((r2.left, r2.right), (Some(i1), Some(i3)));
    assert_eq!((r3.left, r3.right), (Some(i2), None));
    // Left lanes travel -x: the driver's right is +y (outer).
    assert_eq!((l1.left, l1.right, l1.opposite), (None, Some(il2), Some(i1)));
    assert_eq!(l2.left, Some(il1));
    // Marks: the broken mark between -1 and -2 covers the whole lane; lane
    // -2's own mark is broken for 40 m and solid for 60 m.
    assert_eq!(r1.left_mark, MarkType::DoubleSolid);
    assert_eq!(r1.right_mark, MarkType::Broken);
    assert_eq!(r2.left_mark, MarkType::Broken);
    assert_eq!(r2.right_mark, MarkType::Solid);
    assert_eq!(l1.right_mark, MarkType::Broken);
    let map = Map::build(m.map).unwrap();
    // Broken -1|-2 allows the change; -2's dominant right mark is solid.
    let reach = map.reachable_from(i1);
    assert!(reach[i2 as usize] && !reach[i3 as usize] && !reach[il1 as usize]);
    assert!(map.reachable_from(i3)[i1 as usize]);
}

// ---------------------------------------------------------------------------
// A four-way junction: arms E, N, W, S (roads 10-13, 50 m, starting 10 m
// from the centre and running outward), connecting roads 2ij from arm i to
// arm j (straight lines or radius-10 quarter circles).

const DIRS: [(f64, f64); 4] = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)];

fn four_way(arm_extra: &dyn Fn(usize) -> String, conn_extra: &dyn Fn(usize, usize) -> String, tail: &str) -> String {
    let mut body = String::new();
    for (i, d) in DIRS.iter().enumerate() {
        let sec = format!(
            "<laneSection s=\"0\"><left>{}{}</left>{}<right>{}{}</right></laneSection>",
            lane(2, "sidewalk", 2.0, "none", ""),
            lane(1, "driving", 3.5, "solid", ""),
            center("broken"),
            lane(-1, "driving", 3.5, "solid", ""),
            lane(-2, "sidewalk", 2.0, "none", ""),
        );
        let plan = line_geom(10.0 * d.0, 10.0 * d.1, d.1.atan2(d.0), 50.0);
        let mut r = road(&format!("{}", 10 + i), 50.0, "-1", "<predecessor elementType=\"junction\" elementId=\"100\"/>", &plan, &sec);
        r = r.replace("</road>", &format!("{}</road>", arm_extra(i)));
        body += &r;
    }
    let mut conns = String::new();
    for (i, &di) in DIRS.iter().enumerate() {
        for (j, &dj) in DIRS.iter().enumerate() {
            if i == j {
                continue;
            }
            let hdg = (-di.1).atan2(-di.0);
            let (shape, len) = if j == (i + 2) % 4 {
                ("<line/>".to_string(), 20.0)
            } else {
                let left = (-di.0) * dj.1 - (-di.1) * dj.0 > 0.0;
                (format!("<arc curvature=\"{}\"/>", if left { 0.1 } else { -0.1 }), 5.0 * PI)
            };
            let plan = format!("<geometry s=\"0\" x=\"{}\" y=\"{}\" hdg=\"{hdg}\" length=\"{len}\">{shape}</geometry>", 10.0 * di.0, 10.0 * di.1);
            let link = format!(
                "<predecessor elementType=\"road\" elementId=\"{}\" contactPoint=\"start\"/><successor elementType=\"road\" elementId=\"{}\" contactPoint=\"start\"/>",
                10 + i,
                10 + j
            );
            let sec = format!(
                "<laneSection s=\"0\">{}<right>{}</right></laneSection>",
                center("none"),
                lane(-1, "driving", 3.5, "none", "<predecessor id=\"1\"/><successor id=\"-1\"/>")
            );
            let id = format!("2{i}{j}");
            let mut r = road(&id, len, "100", &link, &plan, &sec);
            r = r.replace("</road>", &format!("{}</road>", conn_extra(i, j)));
            body += &r;
            conns += &format!(
                "<connection id=\"{i}{j}\" incomingRoad=\"{}\" connectingRoad=\"{id}\" contactPoint=\"start\"><laneLink from=\"1\" to=\"-1\"/></connection>\n",
                10 + i
            );
        }
    }
    body += &format!("<junction id=\"100\" name=\"j\">\n{conns}</junction>\n");
    body += tail;
    doc(&body)
}

fn plain_four_way() -> String {
    four_way(&|_| String::new(), &|_, _| String::new(), "")
}

#[test]
fn junction_lane_graph() {
    let m = load_str(&plain_four_way(), "four_way", &XodrOptions { lights: LightsMode::Off, ..bare() }).unwrap();
    let s = &m.map;
    assert_eq!(m.stats.junctions, 1);
    assert_eq!(s.junctions.len(), 1);
    assert_eq!(s.junctions[0].source_id, 100);
    for (i, d) in DIRS.iter().enumerate() {
        let (_, inc) = find(s, 10 + i as i64, 1);
        assert!(inc.junction.is_none());
        assert_eq!(inc.successors.len(), 3, "arm {i} feeds three connecting lanes");
        let end = *inc.centerline.last().unwrap();
        assert!(close(end, Vec2::new(10.0 * d.0, 10.0 * d.1) + Vec2::new(-d.1, d.0) * 1.75, 1e-9));
        let mut targets: Vec<i64> = Vec::new();
        for &c in &inc.successors {
            let cl = &s.lanes[c as usize];
            assert_eq!(cl.junction, Some(0));
            assert!(close(cl.centerline[0], end, 1e-9), "connecting lane starts where the arm lane ends");
            assert_eq!(cl.successors.len(), 1);
            let out = &s.lanes[cl.successors[0] as usize];
            assert_eq!(out.source_lane, -1);
            assert!(close(*cl.centerline.last().unwrap(), out.centerline[0], 1e-9));
            targets.push(out.road_id);
        }
        targets.sort();
        let mut want: Vec<i64> = (0..4).filter(|&j| j != i).map(|j| 10 + j as i64).collect();
        want.sort();
        assert_eq!(targets, want);
    }
    let map = Map::build(m.map.clone()).unwrap();
    let j = &map.junctions()[0];
    assert!(j.outline.len() >= 4);
    assert!(convex_contains(&j.outline, &Vec2::new(0.0, 0.0)));
    assert_eq!(map.junction_at(&Vec2::new(1.0, -2.0)), Some(0));
    assert_eq!(map.junction_at(&Vec2::new(30.0, 0.0)), None);
    for l in map.lanes().iter().filter(|l| l.junction.is_some()) {
        for p in l.centerline.points() {
            assert_eq!(map.junction_at(p), Some(0), "connecting lane point {p:?} inside the outline");
        }
    }
    // From an incoming lane, every outgoing lane is reachable.
    let (w_in, _) = find(s, 12, 1);
    let reach = map.reachable_from(w_in);
    for i in [10i64, 11, 13] {
        let (o, _) = find(s, i, -1);
        assert!(reach[o as usize]);
    }
}

fn light_summary(m: &LoadedMap) -> Vec<(i64, u32)> {
    // (road of the governed lane, group) per stop line, sorted.
    let mut v: Vec<(i64, u32)> = m
        .map
        .lights
        .iter()
        .flat_map(|l| l.stop_lines.iter().map(move |s| (m.map.lanes[s.lane as usize].road_id, l.group)))
        .collect();
    v.sort();
    v
}

fn assert_four_way_lights(m: &LoadedMap) {
    let s = &m.map;
    assert_eq!(s.controllers.len(), 1);
    assert_eq!(s.lights.len(), 4);
    let c = &s.controllers[0];
    assert_eq!(c.group_offsets_s, vec![0.0, 13.0]);
    assert_eq!(c.timing, crate::map::LightTiming::for_groups(10.0, 3.0, 2));
    let v = light_summary(m);
    assert_eq!(v.iter().map(|e| e.0).collect::<Vec<_>>(), vec![10, 11, 12, 13]);
    // E/W (10, 12) share a group, N/S (11, 13) the other.
    assert_eq!(v[0].1, v[2].1);
    assert_eq!(v[1].1, v[3].1);
    assert_ne!(v[0].1, v[1].1);
    let map = Map::build(s.clone()).unwrap();
    for i in 0..4i64 {
        let (l, lane) = find(s, 10 + i, 1);
        let (_, stop) = map.stop_on_lane(l).expect("incoming lane is governed");
        assert!((stop.s - lights_len(lane)).abs() < 1e-9, "stop line at the lane's end");
        assert_eq!(stop.trigger_length_m, 6.0);
    }
}

fn lights_len(l: &LaneSpec) -> f64 {
    l.centerline.windows(2).map(|w| (w[1] - w[0]).norm()).sum()
}

#[test]
fn synthesized_lights_at_a_four_way_junction() {
    let m = load_str(&plain_four_way(), "four_way", &bare()).unwrap();
    assert_eq!(m.stats.lights_source, LightsSource::Synthesized);
    assert_eq!(m.stats.synthesized_lights, 4);
    assert_four_way_lights(&m);
    // FromFile on a file without signals gives none; Off gives none.
    for mode in [LightsMode::FromFile, LightsMode::Off] {
        let m = load_str(&plain_four_way(), "four_way", &XodrOptions { lights: mode, ..bare() }).unwrap();
        assert!(m.map.lights.is_empty() && m.map.controllers.is_empty());
        assert_eq!(m.stats.lights_source, LightsSource::None);
    }
}

fn signal(id: &str, orientation: &str, validity: &str) -> String {
    format!(
        "<signals><signal name=\"tl\" id=\"{id}\" s=\"1\" t=\"4\" zOffset=\"0\" hOffset=\"0\" orientation=\"{orientation}\" \
         dynamic=\"yes\" country=\"OpenDRIVE\" type=\"1000001\" subtype=\"-1\" value=\"-1\">{validity}<userData/></signal></signals>"
    )
}

const CONTROLLERS: &str = "<controller id=\"c1\" name=\"ew\"><control signalId=\"s0\" type=\"\"/><control signalId=\"s2\" type=\"\"/></controller>\n\
                           <controller id=\"c2\" name=\"ns\"><control signalId=\"s1\" type=\"\"/><control signalId=\"s3\" type=\"\"/></controller>\n";

#[test]
fn file_signals_by_orientation_and_controllers() {
    // Standard OpenDRIVE: orientation "-" serves the lanes that travel
    // against s, i.e. lane 1 of each arm, which enters the junction.
    let xml = four_way(&|i| signal(&format!("s{i}"), "-", ""), &|_, _| String::new(), CONTROLLERS);
    let m = load_str(&xml, "signals", &bare()).unwrap();
    assert_eq!(m.stats.lights_source, LightsSource::File);
    assert_eq!(m.stats.file_signals, 4);
    assert_eq!(m.stats.file_traffic_lights, 4);
    assert_four_way_lights(&m);
    let l = &m.map.lights[0];
    assert_eq!(l.source_id, "s0");
    // Arm E starts at (10, 0) heading east; t = 4 is north of it.
    assert!(close(l.position, Vec2::new(11.0, 4.0), 1e-9));
    // Synthesize ignores the file.
    let m = load_str(&xml, "signals", &XodrOptions { lights: LightsMode::Synthesize, ..bare() }).unwrap();
    assert_eq!(m.stats.lights_source, LightsSource::Synthesized);
    assert!(m.map.lights[0].source_id.starts_with("synth"));
    // Writers that give the facing direction instead: orientation "+" would
    // select lanes leading away from the junction; the loader uses the
    // direction whose lanes enter it.
    let xml = four_way(&|i| signal(&format!("s{i}"), "+", ""), &|_, _| String::new(), CONTROLLERS);
    assert_four_way_lights(&load_str(&xml, "signals", &bare()).unwrap());
    // Explicit validity on the signal's own road.
    let xml = four_way(&|i| signal(&format!("s{i}"), "none", "<validity fromLane=\"1\" toLane=\"1\"/>"), &|_, _| String::new(), CONTROLLERS);
    assert_four_way_lights(&load_str(&xml, "signals", &bare()).unwrap());
}

#[test]
fn carla_style_signal_references() {
    // CARLA (RoadRunner): the signal's own validity is 0..0 and its
    // orientation names the facing; references on the connecting roads name
    // the governed lanes.
    let xml = four_way(
        &|i| signal(&format!("s{i}"), "+", "<validity fromLane=\"0\" toLane=\"0\"/>"),
        &|i, _| format!("<signals><signalReference id=\"s{i}\" s=\"0.6\" t=\"0\" orientation=\"-\"><validity fromLane=\"-1\" toLane=\"-1\"/></signalReference></signals>"),
        "",
    );
    let m = load_str(&xml, "carla", &bare()).unwrap();
    assert_four_way_lights(&m);
}

// ---------------------------------------------------------------------------
// Malformed input.

fn load_err(xml: &str) -> String {
    match load_str(xml, "bad.xodr", &bare()) {
        Ok(_) => panic!("loaded a malformed file"),
        Err(e) => {
            assert!(matches!(e, SimError::Map { .. }), "{e:?}");
            let s = e.to_string();
            assert!(s.contains("bad.xodr"), "error names the file: {s}");
            s
        }
    }
}

#[test]
fn malformed_input_names_file_and_element() {
    let good = straight_road();
    // Truncated XML.
    let e = load_err(&good[..good.len() / 2]);
    assert!(e.contains("malformed XML"), "{e}");
    assert!(load_err("").contains("malformed XML"));
    assert!(load_err("<html/>").contains("not <OpenDRIVE>"));
    assert!(load_err("<OpenDRIVE/>").contains("no <road>"));
    // Missing required attributes.
    let e = load_err(&good.replace(" hdg=\"0\"", ""));
    assert!(e.contains("road 1") && e.contains("<geometry>") && e.contains("`hdg`"), "{e}");
    let e = load_err(&good.replace("<lane id=\"-1\" type=\"driving\"", "<lane type=\"driving\""));
    assert!(e.contains("road 1 lane section 0") && e.contains("`id`"), "{e}");
    let e = load_err(&good.replace("<road name=\"r1\" length=\"100\"", "<road name=\"r1\""));
    assert!(e.contains("road 1") && e.contains("`length`"), "{e}");
    let e = load_err(&good.replace("<line/>", ""));
    assert!(e.contains("road 1") && e.contains("no <line>"), "{e}");
    // Non-numbers, NaN, huge coordinates.
    let e = load_err(&good.replace("x=\"0\"", "x=\"abc\""));
    assert!(e.contains("road 1") && e.contains("not a number"), "{e}");
    let e = load_err(&good.replace("x=\"0\"", "x=\"NaN\""));
    assert!(e.contains("road 1") && e.contains("not finite"), "{e}");
    let e = load_err(&good.replace("y=\"0\"", "y=\"inf\""));
    assert!(e.contains("not finite"), "{e}");
    let e = load_err(&good.replace("x=\"0\"", "x=\"1e300\""));
    assert!(e.contains("road 1") && e.contains("1000 km"), "{e}");
    let e = load_err(&good.replace("length=\"100\"><line/>", "length=\"1e9\"><line/>"));
    assert!(e.contains("road 1") && e.contains("length"), "{e}");
    // Widths: negative over the whole section is an error, naming the lane.
    let e = load_err(&good.replace(
        "<lane id=\"-1\" type=\"driving\" level=\"false\"><link></link><width sOffset=\"0\" a=\"3.5\"",
        "<lane id=\"-1\" type=\"driving\" level=\"false\"><link></link><width sOffset=\"0\" a=\"-3.5\"",
    ));
    assert!(e.contains("road 1 lane section 0 lane -1") && e.contains("negative"), "{e}");
    let e = load_err(&good.replace("a=\"3.5\"", "a=\"NaN\""));
    assert!(e.contains("road 1 lane section 0 lane") && e.contains("not finite"), "{e}");
    // A width whose polynomial overflows.
    let e = load_err(&good.replace("a=\"3.5\" b=\"0\" c=\"0\" d=\"0\"", "a=\"3.5\" b=\"0\" c=\"0\" d=\"1e300\""));
    assert!(e.contains("road 1 lane section 0 lane"), "{e}");
    // Dangling links.
    let e = load_err(&good.replace("<link></link>\n<type", "<link><successor elementType=\"road\" elementId=\"99\" contactPoint=\"start\"/></link>\n<type"));
    assert!(e.contains("road 1") && e.contains("road 99 does not exist"), "{e}");
    let e = load_err(&good.replace("junction=\"-1\"", "junction=\"7\""));
    assert!(e.contains("road 1") && e.contains("junction 7 does not exist"), "{e}");
    let e = load_err(&good.replace("<link></link>\n<type", "<link><successor elementType=\"junction\" elementId=\"5\"/></link>\n<type"));
    assert!(e.contains("junction 5 does not exist"), "{e}");
    let e = load_err(&good.replace("<link></link>\n<type", "<link><successor elementType=\"planet\" elementId=\"5\"/></link>\n<type"));
    assert!(e.contains("elementType"), "{e}");
    // Dangling lane link of a driving lane (to another road, and across
    // sections).
    let two = straight_road().replace("</OpenDRIVE>", &road("2", 10.0, "-1", "", &line_geom(100.0, 0.0, 0.0, 10.0), &format!(
        "<laneSection s=\"0\">{}<right>{}</right></laneSection>", center("none"), lane(-1, "driving", 3.5, "solid", "")))) + "</OpenDRIVE>";
    let bad = two
        .replacen("<link></link>\n<type", "<link><successor elementType=\"road\" elementId=\"2\" contactPoint=\"start\"/></link>\n<type", 1)
        .replace("<lane id=\"-1\" type=\"driving\" level=\"false\"><link></link>", "<lane id=\"-1\" type=\"driving\" level=\"false\"><link><successor id=\"-4\"/></link>");
    let e = load_err(&bad);
    assert!(e.contains("road 1 lane -1") && e.contains("lane -4 does not exist"), "{e}");
    // Junction connections to roads or lanes that do not exist.
    let e = load_err(&plain_four_way().replace("connectingRoad=\"201\"", "connectingRoad=\"299\""));
    assert!(e.contains("junction 100 connection 01") && e.contains("road 299 does not exist"), "{e}");
    let e = load_err(&plain_four_way().replace("<laneLink from=\"1\" to=\"-1\"/></connection>", "<laneLink from=\"3\" to=\"-1\"/></connection>"));
    assert!(e.contains("junction 100 connection") && e.contains("lane 3 does not exist"), "{e}");
    // Duplicate ids and misplaced lanes.
    let e = load_err(&two.replace("id=\"2\" junction", "id=\"1\" junction"));
    assert!(e.contains("road 1") && e.contains("duplicate road id"), "{e}");
    let e = load_err(&good.replace("<lane id=\"-2\"", "<lane id=\"-1\""));
    assert!(e.contains("duplicate lane id -1"), "{e}");
    let e = load_err(&good.replace("<lane id=\"-2\"", "<lane id=\"3\""));
    assert!(e.contains("does not belong in <right>"), "{e}");
    // A lane section beyond the road.
    let e = load_err(&good.replace("<laneSection s=\"0\">", "<laneSection s=\"500\">"));
    assert!(e.contains("road 1") && e.contains("outside the road"), "{e}");
    // Limits that bound the work a file can cause.
    let e = load_err(&good.replace("<line/>", "<paramPoly3 aU=\"0\" bU=\"1\" cU=\"0\" dU=\"8\" aV=\"0\" bV=\"0\" cV=\"0\" dV=\"0\" pRange=\"normalized\"/>"));
    assert!(e.contains("road 1") && e.contains("<paramPoly3>") && e.contains("the curve is"), "{e}");
    let e = load_err(&good.replace("<line/>", "<arc curvature=\"50\"/>"));
    assert!(e.contains("road 1") && e.contains("turns by more than"), "{e}");
    let e = load_err(&good.replace("<line/>", "<spiral curvStart=\"0\" curvEnd=\"5000\"/>"));
    assert!(e.contains("road 1") && e.contains("curvEnd"), "{e}");
    let e = load_err(&good.replace("a=\"3.5\" b=\"0\"", "a=\"3500\" b=\"0\""));
    assert!(e.contains("road 1 lane section 0 lane") && e.contains("width"), "{e}");
    let far = straight_road().replace("</OpenDRIVE>", &road("2", 10.0, "-1", "", &line_geom(900000.0, 900000.0, 0.0, 10.0), &format!(
        "<laneSection s=\"0\">{}<right>{}</right></laneSection>", center("none"), lane(-1, "driving", 3.5, "solid", "")))) + "</OpenDRIVE>";
    let e = load_err(&far);
    assert!(e.contains("spans") && e.contains("km"), "{e}");
    let many: String = (1..=501).map(|i| lane(-i, "driving", 0.5, "none", "")).collect();
    let e = load_err(&good.replace("<right>", &format!("<right>{many}")).replace(&lane(-1, "driving", 3.5, "solid", ""), "").replace(&lane(-2, "sidewalk", 2.0, "none", ""), ""));
    assert!(e.contains("road 1 lane section 0") && e.contains("lanes in one lane section"), "{e}");
    // planView shorter than the road.
    let e = load_err(&good.replace("length=\"100\"><line/>", "length=\"10\"><line/>"));
    assert!(e.contains("road 1") && e.contains("planView ends"), "{e}");
}

#[test]
fn tolerated_input() {
    let good = straight_road();
    // Unknown elements and attributes anywhere are ignored.
    let extra = good
        .replace("<planView>", "<planView><vendor x=\"1\"><deep/></vendor>")
        .replace("<lanes>", "<lanes><surprise/>")
        .replace("<lane id=\"-1\" type=\"driving\"", "<lane id=\"-1\" foo=\"bar\" type=\"driving\"")
        .replace("</road>", "<userData><anything/></userData><objects><object id=\"1\"/></objects></road><mystery/>");
    let m = load_str(&extra, "extra", &bare()).unwrap();
    assert_eq!(m.map.lanes.len(), 4);
    // A lane that opens from zero width: widths clamp to the minimum.
    let opening = good.replace(
        "<lane id=\"-2\" type=\"sidewalk\" level=\"false\"><link></link><width sOffset=\"0\" a=\"2\"",
        "<lane id=\"-2\" type=\"sidewalk\" level=\"false\"><link></link><width sOffset=\"0\" a=\"0\" b=\"0.02\"",
    ).replace("<width sOffset=\"0\" a=\"0\" b=\"0.02\" b=\"0\"", "<width sOffset=\"0\" a=\"0\" b=\"0.02\"");
    let m = load_str(&opening, "opening", &bare()).unwrap();
    let (_, sw) = find(&m.map, 1, -2);
    assert_eq!(sw.widths[0], lanes::MIN_WIDTH_M);
    assert!((sw.widths.last().unwrap() - 2.0).abs() < 1e-9);
    Map::build(m.map).unwrap();
    // A dangling lane link on a non-driving lane (as in CARLA's Town07) is
    // counted and ignored.
    let dangling = good.replace(
        "<lane id=\"-2\" type=\"sidewalk\" level=\"false\"><link></link>",
        "<lane id=\"-2\" type=\"sidewalk\" level=\"false\"><link><successor id=\"-9\"/></link>",
    );
    let dangling = dangling.replace("<link></link>\n<type", "<link><successor elementType=\"road\" elementId=\"1\" contactPoint=\"start\"/></link>\n<type");
    let m = load_str(&dangling, "dangling", &bare()).unwrap();
    assert_eq!(m.stats.dangling_lane_links, 1);
    // Lane ids written as floats, mixed-case types.
    let m = load_str(&good.replace("id=\"-1\" type=\"driving\"", "id=\"-1.0\" type=\"Driving\""), "f", &bare()).unwrap();
    assert_eq!(find(&m.map, 1, -1).1.kind, LaneType::Driving);
}

#[test]
fn io_and_option_errors() {
    let e = load_file(Path::new("/nonexistent/dir/Town99.xodr"), &bare()).unwrap_err();
    assert!(matches!(e, SimError::Io { .. }), "{e:?}");
    assert!(e.to_string().contains("Town99.xodr"));
    let e = load_str(&straight_road(), "x", &XodrOptions { sample_step_m: 0.0, ..bare() }).unwrap_err();
    assert!(matches!(e, SimError::Config { .. }), "{e:?}");
    let e = load_str(&straight_road(), "x", &XodrOptions { sample_step_m: f64::NAN, ..bare() }).unwrap_err();
    assert!(matches!(e, SimError::Config { .. }));
    // load_file names the map after the stem and errors after the path.
    let dir = std::env::temp_dir().join(format!("coral-xodr-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("Tiny.xodr");
    std::fs::write(&p, straight_road()).unwrap();
    assert_eq!(load_file(&p, &bare()).unwrap().map.name, "Tiny");
    let q = dir.join("Broken.xodr");
    std::fs::write(&q, &straight_road()[..200]).unwrap();
    let e = load_file(&q, &bare()).unwrap_err().to_string();
    assert!(e.contains(&q.display().to_string()), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn options_serde() {
    let o: XodrOptions = serde_json::from_str("{}").unwrap();
    assert_eq!(o, XodrOptions::default());
    assert_eq!(o.lights, LightsMode::Auto);
    assert!(o.synthesize_scene && o.derive_sidewalks && o.sample_step_m == 1.0);
    let o: XodrOptions = serde_json::from_str("{\"lights\": \"from_file\", \"scene_seed\": 7}").unwrap();
    assert_eq!((o.lights, o.scene_seed), (LightsMode::FromFile, 7));
    assert!(serde_json::from_str::<XodrOptions>("{\"light\": \"off\"}").is_err());
    assert_eq!(serde_json::to_string(&LightsMode::Synthesize).unwrap(), "\"synthesize\"");
}

// ---------------------------------------------------------------------------
// Scene synthesis.

/// Samples every obstacle's footprint densely; returns the worst surface
/// found under a tall obstacle and under a curb.
fn check_obstacles(map: &Map, obstacles: &[Obstacle]) {
    for (i, o) in obstacles.iter().enumerate() {
        let mut pts = Vec::new();
        match &o.shape {
            ObstacleShape::Circle { center, radius_m } => {
                for k in 0..32 {
                    let a = k as f64 * PI / 16.0;
                    for f in [0.0, 0.5, 1.0] {
                        pts.push(Vec2::new(center[0] + f * radius_m * a.cos(), center[1] + f * radius_m * a.sin()));
                    }
                }
            }
            ObstacleShape::Box { center, half_length_m, half_width_m, yaw_rad } => {
                let u = Vec2::new(yaw_rad.cos(), yaw_rad.sin());
                let v = Vec2::new(-u.y, u.x);
                let (nl, nw) = ((half_length_m * 10.0).ceil() as i32, (half_width_m * 10.0).ceil() as i32);
                for a in -nl..=nl {
                    for b in -nw..=nw {
                        pts.push(Vec2::new(center[0], center[1]) + u * (half_length_m * a as f64 / nl as f64) + v * (half_width_m * b as f64 / nw.max(1) as f64));
                    }
                }
            }
            ObstacleShape::Polygon { .. } => unreachable!(),
        }
        for p in pts {
            let s = map.surface_at(&p);
            if o.class == ObstacleClass::Curb {
                assert_ne!(s, Surface::Driving, "curb {i} on a driving lane or junction at {p:?}");
            } else {
                assert_eq!(s, Surface::OffRoad, "{:?} {i} on a lane or junction at {p:?}", o.class);
            }
        }
    }
}

#[test]
fn scene_is_seeded_and_clear_of_lanes() {
    let xml = plain_four_way();
    let opts = XodrOptions { scene_seed: 3, ..XodrOptions::default() };
    let a = load_str(&xml, "scene", &opts).unwrap();
    let b = load_str(&xml, "scene", &opts).unwrap();
    let c = load_str(&xml, "scene", &XodrOptions { scene_seed: 4, ..opts }).unwrap();
    assert_eq!(a.obstacles, b.obstacles, "same seed, same scene");
    assert_ne!(a.obstacles, c.obstacles, "another seed, another scene");
    let count = |m: &LoadedMap, k: ObstacleClass| m.obstacles.iter().filter(|o| o.class == k).count();
    assert!(count(&a, ObstacleClass::Curb) > 20, "curbs along the sidewalks");
    assert!(count(&a, ObstacleClass::Building) + count(&a, ObstacleClass::Wall) > 0);
    assert!(count(&a, ObstacleClass::Tree) > 0 && count(&a, ObstacleClass::Pole) > 0);
    for o in &a.obstacles {
        if o.class == ObstacleClass::Curb {
            assert_eq!(o.height_m, 0.15);
        }
        if let ObstacleShape::Circle { radius_m, .. } = o.shape {
            match o.class {
                ObstacleClass::Pole => assert_eq!(radius_m, 0.15),
                ObstacleClass::Tree => assert!((0.3..=0.5).contains(&radius_m)),
                _ => {}
            }
        }
    }
    let map = Map::build(a.map.clone()).unwrap();
    check_obstacles(&map, &a.obstacles);
    Scene::new(a.obstacles.clone()).unwrap();
    assert_eq!(a.stats.obstacles, a.obstacles.len());
}

#[test]
fn sidewalks_are_derived_where_missing() {
    let sec = format!(
        "<laneSection s=\"0\"><left>{}</left>{}<right>{}{}</right></laneSection>",
        lane(1, "driving", 3.5, "solid", ""),
        center("broken"),
        lane(-1, "driving", 3.5, "solid", ""),
        lane(-2, "shoulder", 0.5, "solid", ""),
    );
    let xml = doc(&road("4", 80.0, "-1", "", &line_geom(0.0, 0.0, 0.0, 80.0), &sec));
    let m = load_str(&xml, "bare_road", &XodrOptions::default()).unwrap();
    assert_eq!(m.stats.derived_sidewalks, 2);
    let map = Map::build(m.map.clone()).unwrap();
    // Right: beyond the shoulder (y in [-6, -4]); left: beyond lane 1.
    assert_eq!(map.surface_at(&Vec2::new(40.0, -5.0)), Surface::Sidewalk);
    assert_eq!(map.surface_at(&Vec2::new(40.0, 4.5)), Surface::Sidewalk);
    assert_eq!(map.surface_at(&Vec2::new(40.0, 7.0)), Surface::OffRoad);
    let walks: Vec<&LaneSpec> = m.map.lanes.iter().filter(|l| l.kind == LaneType::Sidewalk).collect();
    assert_eq!(walks.len(), 2);
    assert!(walks.iter().all(|l| l.widths.iter().all(|&w| w == 2.0) && l.successors.is_empty()));
    // Curbs along both derived sidewalks (one borders a shoulder, one a
    // driving lane), and nothing on the road.
    assert!(m.obstacles.iter().filter(|o| o.class == ObstacleClass::Curb).count() >= 40);
    check_obstacles(&map, &m.obstacles);
    // Off: no derived lanes.
    let m = load_str(&xml, "bare_road", &XodrOptions { derive_sidewalks: false, ..XodrOptions::default() }).unwrap();
    assert_eq!(m.stats.derived_sidewalks, 0);
    assert_eq!(m.map.lanes.len(), 3);
}

// ---------------------------------------------------------------------------
// Robustness: XML-aware random mutations never panic, and whatever loads
// builds.

/// Tiny deterministic generator (splitmix64).
struct Mix(u64);
impl Mix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

const WEIRD: [&str; 16] = [
    "NaN", "-inf", "1e308", "-1e308", "0", "-0", "-3.5", "1e-320", "1e6", "-1", "abc", "", "99999999999", "0.0000001", "-200", "3",
];

/// One XML-aware mutation of `xml`: replace an attribute value, delete or
/// duplicate an element, swap two attribute values, or cut the text.
fn mutate(xml: &str, rng: &mut Mix) -> String {
    let quotes: Vec<usize> = xml.match_indices('"').map(|(i, _)| i).collect();
    let tags: Vec<usize> = xml.match_indices('<').map(|(i, _)| i).collect();
    match rng.below(6) {
        0 | 1 if quotes.len() >= 2 => {
            let k = rng.below(quotes.len() / 2) * 2;
            let (a, b) = (quotes[k], quotes[k + 1]);
            let w = WEIRD[rng.below(WEIRD.len())];
            format!("{}\"{w}\"{}", &xml[..a], &xml[b + 1..])
        }
        2 if tags.len() >= 2 => {
            // Delete from one tag start to the next.
            let k = rng.below(tags.len() - 1);
            format!("{}{}", &xml[..tags[k]], &xml[tags[k + 1]..])
        }
        3 if tags.len() >= 3 => {
            // Duplicate a tag-to-tag span.
            let k = rng.below(tags.len() - 2);
            let span = &xml[tags[k]..tags[k + 1]];
            format!("{}{span}{}", &xml[..tags[k + 1]], &xml[tags[k + 1]..])
        }
        4 if quotes.len() >= 4 => {
            let k1 = rng.below(quotes.len() / 2) * 2;
            let k2 = rng.below(quotes.len() / 2) * 2;
            let (a1, b1, a2, b2) = (quotes[k1], quotes[k1 + 1], quotes[k2], quotes[k2 + 1]);
            if b1 < a2 {
                format!("{}{}{}{}{}", &xml[..a1], &xml[a2..=b2], &xml[b1 + 1..a2], &xml[a1..=b1], &xml[b2 + 1..])
            } else {
                xml.to_string()
            }
        }
        _ => {
            let mut cut = rng.below(xml.len());
            while !xml.is_char_boundary(cut) {
                cut -= 1;
            }
            xml[..cut].to_string()
        }
    }
}

/// Loads a mutated file; panics only if the loader does (or returns a map
/// that does not build).
fn try_mutant(xml: &str, opts: &XodrOptions) -> bool {
    match load_str(xml, "mutant", opts) {
        Ok(m) => {
            Map::build(m.map).expect("a loaded map builds");
            Scene::new(m.obstacles).expect("synthesized obstacles are valid");
            true
        }
        Err(_) => false,
    }
}

#[test]
fn mutations_never_panic() {
    let seeds = [straight_road(), plain_four_way(), four_way(&|i| signal(&format!("s{i}"), "-", ""), &|_, _| String::new(), CONTROLLERS)];
    let mut rng = Mix(0xC0FFEE);
    let (mut ok, mut err) = (0, 0);
    for k in 0..300 {
        let mut x = seeds[k % seeds.len()].clone();
        for _ in 0..1 + rng.below(3) {
            x = mutate(&x, &mut rng);
        }
        let opts = if k % 2 == 0 { XodrOptions::default() } else { bare() };
        if try_mutant(&x, &opts) { ok += 1 } else { err += 1 }
    }
    assert!(ok > 10 && err > 10, "{ok} loaded, {err} rejected");
}

/// Long run over a real town: `cargo test --release -p coral-sim -- --ignored
/// xodr_mutation_soak` (MUTATION_CASES, default 2000).
#[test]
#[ignore]
fn xodr_mutation_soak() {
    let p = Path::new(CARLA_DIR).join("Town01.xodr");
    let Ok(town) = std::fs::read_to_string(&p) else {
        eprintln!("skipping: {} is absent", p.display());
        return;
    };
    let n: usize = std::env::var("MUTATION_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(2000);
    let mut rng = Mix(std::env::var("MUTATION_SEED").ok().and_then(|v| v.parse().ok()).unwrap_or(1));
    let (mut ok, mut err) = (0, 0);
    for k in 0..n {
        let mut x = town.clone();
        for _ in 0..1 + rng.below(4) {
            x = mutate(&x, &mut rng);
        }
        let opts = if k % 4 == 0 { XodrOptions::default() } else { bare() };
        if try_mutant(&x, &opts) { ok += 1 } else { err += 1 }
    }
    println!("{n} mutants of Town01: {ok} loaded, {err} rejected, no panic");
}

// ---------------------------------------------------------------------------
// The shared CARLA towns.

fn town_path(t: &str) -> Option<std::path::PathBuf> {
    let dir = Path::new(CARLA_DIR);
    if !dir.is_dir() {
        eprintln!("skipping CARLA town tests: {CARLA_DIR} is absent");
        return None;
    }
    let p = dir.join(format!("{t}.xodr"));
    if !p.is_file() {
        eprintln!("skipping {t}: {} is absent", p.display());
        return None;
    }
    Some(p)
}

#[test]
fn carla_towns() {
    for t in TOWNS {
        let Some(p) = town_path(t) else { continue };
        let t0 = std::time::Instant::now();
        let m = load_file(&p, &XodrOptions::default()).unwrap_or_else(|e| panic!("{t}: {e}"));
        let load = t0.elapsed();
        assert_eq!(m.map.name, t);
        let map = Map::build(m.map.clone()).unwrap_or_else(|e| panic!("{t}: {e}"));
        let scene = Scene::new(m.obstacles.clone()).unwrap_or_else(|e| panic!("{t}: {e}"));
        let s = &m.stats;
        println!(
            "{t}: {} roads, {} junctions, {} lanes {:?}, {} derived sidewalks, {} successor links; lights {:?}: {} lights, {} controllers, {} stop lines (file: {} signals, {} traffic lights); {} obstacles {:?}; folded sections {}; load {:.1} ms (debug-test build)",
            s.roads, s.junctions, s.lanes,
            map.lane_counts().iter().filter(|e| e.1 > 0).map(|e| format!("{}={}", e.0.name(), e.1)).collect::<Vec<_>>(),
            s.derived_sidewalks, s.successor_links, s.lights_source, s.lights, s.controllers, s.stop_lines,
            s.file_signals, s.file_traffic_lights, scene.len(), s.obstacles_by_class.iter().filter(|e| e.1 > 0).collect::<Vec<_>>(),
            s.folded_sections, load.as_secs_f64() * 1e3,
        );
        assert!(s.junctions > 0 && map.junctions().iter().all(|j| j.outline.len() >= 3), "{t}: junction outlines");

        // Reachability: from every driving lane, >= 90 % of driving lanes.
        let driving: Vec<LaneId> = map.driving_lanes().map(|l| l.id).collect();
        let mut worst = (1.0f64, 0);
        for &d in &driving {
            let r = map.reachable_from(d);
            let f = driving.iter().filter(|&&x| r[x as usize]).count() as f64 / driving.len() as f64;
            if f < worst.0 {
                worst = (f, d);
            }
        }
        let mut groups = [0usize; 5];
        for c in map.controllers() {
            groups[c.group_offsets_s.len().min(4)] += 1;
        }
        println!("{t}: controllers by signal-group count (1, 2, 3, 4): {:?}", &groups[1..]);
        println!("{t}: worst reachability {:.1} % of {} driving lanes (from lane {})", worst.0 * 100.0, driving.len(), worst.1);
        assert!(worst.0 >= 0.9, "{t}: from lane {} only {:.1} % of driving lanes are reachable", worst.1, worst.0 * 100.0);

        // Successor links are geometrically contiguous.
        for l in map.lanes() {
            for &n in &l.successors {
                let gap = (l.centerline.last() - map.lane(n).centerline.first()).norm();
                assert!(gap <= 0.1, "{t}: lane {} (road {}, lane {}) -> {} gap {gap:.3} m", l.id, l.road_id, l.source_lane, n);
            }
        }

        // Lights: Town05's are synthesized, the others come from the file.
        let want = if t == "Town05" { LightsSource::Synthesized } else { LightsSource::File };
        assert_eq!(s.lights_source, want, "{t}");
        assert!(!map.lights().is_empty(), "{t}: no lights");
        for light in map.lights() {
            for sl in &light.stop_lines {
                let lane = map.lane(sl.lane);
                assert_eq!(lane.kind, LaneType::Driving);
                assert!(lane.junction.is_none(), "{t}: stop line inside a junction");
                assert!((sl.s - lane.length()).abs() < 1e-6, "{t}: stop line at the lane end");
                assert!(lane.successors.iter().any(|&n| map.lane(n).junction.is_some()), "{t}: governed lane leads into a junction");
            }
        }

        // Obstacles never on a driving lane or junction (tall ones on no lane).
        check_obstacles(&map, &m.obstacles);
    }
}

#[test]
fn carla_town_light_modes() {
    let Some(p) = town_path("Town01") else { return };
    let m = load_file(&p, &XodrOptions { lights: LightsMode::Synthesize, ..bare() }).unwrap();
    assert_eq!(m.stats.lights_source, LightsSource::Synthesized);
    // Town01's junctions are T-junctions: three incoming roads each.
    assert_eq!(m.map.controllers.len(), 12);
    assert_eq!(m.map.lights.len(), 36);
    let m = load_file(&p, &XodrOptions { lights: LightsMode::Off, ..bare() }).unwrap();
    assert!(m.map.lights.is_empty());
    if let Some(p5) = town_path("Town05") {
        let m = load_file(&p5, &XodrOptions { lights: LightsMode::FromFile, ..bare() }).unwrap();
        assert!(m.map.lights.is_empty(), "Town05 has no signal elements");
    }
}

/// Regenerates the libFuzzer seeds in `fuzz/seeds/xodr_load` from the maps
/// above (`features.xodr` there is hand-written).
#[test]
#[ignore]
fn write_fuzz_seeds() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds/xodr_load");
    let seeds = [
        ("straight.xodr", straight_road()),
        ("four_way.xodr", plain_four_way()),
        ("four_way_signals.xodr", four_way(&|i| signal(&format!("s{i}"), "-", ""), &|_, _| String::new(), CONTROLLERS)),
        ("four_way_carla_refs.xodr", four_way(
            &|i| signal(&format!("s{i}"), "+", "<validity fromLane=\"0\" toLane=\"0\"/>"),
            &|i, _| format!("<signals><signalReference id=\"s{i}\" s=\"0.6\" t=\"0\" orientation=\"-\"><validity fromLane=\"-1\" toLane=\"-1\"/></signalReference></signals>"),
            "",
        )),
    ];
    for (n, x) in seeds {
        std::fs::write(dir.join(n), x).unwrap();
    }
}
