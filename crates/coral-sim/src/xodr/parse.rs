//! XML -> raw OpenDRIVE records (roads, lane sections, junctions, signals,
//! controllers), with every attribute checked as it is read.
//!
//! Unknown elements and attributes are ignored (OpenDRIVE allows user data
//! anywhere). Required attributes that are missing or not finite numbers are
//! errors naming the file, the road / junction / controller, the element and
//! its line.

use std::collections::HashMap;

use roxmltree::{Document, Node};

use super::geometry::{Cubic, Geometry, RefLine, MAX_TURN_RAD, PARAM_LENGTH_TOL};
use crate::error::{Result, SimError};
use crate::map::LaneType;

/// Largest road or record length accepted, metres (100 km).
pub(crate) const MAX_LENGTH_M: f64 = 1.0e5;
/// Largest absolute coordinate accepted, metres (the map's own limit).
pub(crate) const MAX_COORD_M: f64 = 1.0e6;
/// Most lanes one lane section may have.
pub(crate) const MAX_LANES_PER_SECTION: usize = 500;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) enum Contact {
    Start,
    End,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ElemKind {
    Road,
    Junction,
}

/// A road's `<predecessor>` / `<successor>`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Link {
    pub kind: ElemKind,
    pub id: String,
    pub contact: Option<Contact>,
    pub line: u32,
}

/// One painted line of a mark.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Line {
    Solid,
    Broken,
}

/// A `<roadMark>` type as lines. Doubles list their lines from the inside
/// of the road out (for the centre lane: left to right looking along +s),
/// as OpenDRIVE and CARLA read them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum MarkRaw {
    None,
    Single(Line),
    Double(Line, Line),
}

impl MarkRaw {
    /// `botts dots` count as a broken line, `curb` and `grass` as a solid
    /// one (crossing them leaves the carriageway); `edge`, `custom` and
    /// unknown types paint nothing.
    pub fn from_type(t: &str) -> MarkRaw {
        use Line::*;
        match t.trim().to_ascii_lowercase().as_str() {
            "solid" | "curb" | "grass" => MarkRaw::Single(Solid),
            "broken" | "botts dots" | "bottsdots" => MarkRaw::Single(Broken),
            "solid solid" => MarkRaw::Double(Solid, Solid),
            "solid broken" => MarkRaw::Double(Solid, Broken),
            "broken solid" => MarkRaw::Double(Broken, Solid),
            "broken broken" => MarkRaw::Double(Broken, Broken),
            _ => MarkRaw::None,
        }
    }
}

#[derive(Debug, Clone)]
pub(crate) struct RawLane {
    pub id: i32,
    pub kind: LaneType,
    /// Width records, `s0` absolute on the road.
    pub widths: Vec<Cubic>,
    /// Border records (outer border distance from the centre lane), `s0`
    /// absolute; used only when the lane has no width records.
    pub borders: Vec<Cubic>,
    /// Marks on the lane's outer edge: (absolute start s, mark).
    pub marks: Vec<(f64, MarkRaw)>,
    pub pred: Vec<i32>,
    pub succ: Vec<i32>,
    /// Lane speed records: (absolute start s, m/s).
    pub speed: Vec<(f64, f64)>,
    pub line: u32,
}

#[derive(Debug, Clone)]
pub(crate) struct RawSection {
    pub s: f64,
    pub single_side: bool,
    /// Left lanes, ids ascending (1, 2, ...).
    pub left: Vec<RawLane>,
    /// Right lanes, ids descending (-1, -2, ...).
    pub right: Vec<RawLane>,
    pub center_marks: Vec<(f64, MarkRaw)>,
    pub line: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Orientation {
    Plus,
    Minus,
    Both,
}

#[derive(Debug, Clone)]
pub(crate) struct RawSignal {
    pub id: String,
    pub s: f64,
    pub t: f64,
    pub orientation: Orientation,
    pub kind: String,
    /// Lane ranges (from, to), lane 0 excluded when expanded.
    pub validity: Vec<(i32, i32)>,
}

#[derive(Debug, Clone)]
pub(crate) struct RawSignalRef {
    pub id: String,
    pub s: f64,
    pub orientation: Orientation,
    pub validity: Vec<(i32, i32)>,
}

#[derive(Debug, Clone)]
pub(crate) struct RawRoad {
    pub id: String,
    pub num_id: i64,
    pub length: f64,
    /// The junction id, `None` for `-1`.
    pub junction: Option<String>,
    pub pred: Option<Link>,
    pub succ: Option<Link>,
    /// Left-hand traffic (`rule="LHT"`): left lanes run along +s.
    pub lht: bool,
    pub refline: RefLine,
    pub lane_offsets: Vec<Cubic>,
    pub sections: Vec<RawSection>,
    /// Road type speed records: (s, m/s).
    pub speed: Vec<(f64, f64)>,
    pub signals: Vec<RawSignal>,
    pub signal_refs: Vec<RawSignalRef>,
    pub line: u32,
}

#[derive(Debug, Clone)]
pub(crate) struct RawConnection {
    pub id: String,
    pub incoming: String,
    /// `connectingRoad`, or `linkedRoad` of a direct junction.
    pub connecting: String,
    pub contact: Option<Contact>,
    pub lane_links: Vec<(i32, i32)>,
    pub line: u32,
}

#[derive(Debug, Clone)]
pub(crate) struct RawJunction {
    pub id: String,
    pub num_id: i64,
    pub connections: Vec<RawConnection>,
}

#[derive(Debug, Clone)]
pub(crate) struct RawController {
    pub id: String,
    pub signals: Vec<String>,
}

#[derive(Debug, Clone, Default)]
pub(crate) struct RawDoc {
    pub roads: Vec<RawRoad>,
    pub junctions: Vec<RawJunction>,
    pub controllers: Vec<RawController>,
    pub road_index: HashMap<String, usize>,
    pub junction_index: HashMap<String, usize>,
    /// Every `<signal>` element, of any type.
    pub signal_count: usize,
}

/// What an error is about; formatted only when an error is raised.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Owner<'a> {
    /// An element whose id is not known yet ("road", "junction", ...).
    Top(&'static str),
    Road(&'a str),
    Section(&'a str, usize),
    Lane(&'a str, usize, i32),
    Junction(&'a str),
    Connection(&'a str, &'a str),
    Controller(&'a str),
}

impl std::fmt::Display for Owner<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Owner::Top(t) => write!(f, "{t}"),
            Owner::Road(r) => write!(f, "road {r}"),
            Owner::Section(r, k) => write!(f, "road {r} lane section {k}"),
            Owner::Lane(r, k, l) => write!(f, "road {r} lane section {k} lane {l}"),
            Owner::Junction(j) => write!(f, "junction {j}"),
            Owner::Connection(j, c) => write!(f, "junction {j} connection {c}"),
            Owner::Controller(c) => write!(f, "controller {c}"),
        }
    }
}

/// Parsing context: the file label and the document (for line numbers).
pub(crate) struct Ctx<'a> {
    pub file: &'a str,
    /// Byte offsets of the line breaks of the input, for line numbers
    /// (`roxmltree::Document::text_pos_at` rescans from the start each call).
    pub breaks: Vec<usize>,
}

impl Ctx<'_> {
    pub fn line(&self, n: Node) -> u32 {
        let pos = n.range().start;
        (self.breaks.partition_point(|&b| b < pos) + 1) as u32
    }

    /// An error at element `n` of `owner` ("road 12", "junction 3").
    pub fn err(&self, owner: Owner, n: Node, reason: impl std::fmt::Display) -> SimError {
        SimError::map(format!("{}: {owner}", self.file), format!("<{}> at line {}: {reason}", n.tag_name().name(), self.line(n)))
    }

    fn req<'n>(&self, owner: Owner, n: Node<'n, '_>, name: &str) -> Result<&'n str> {
        n.attribute(name).ok_or_else(|| self.err(owner, n, format!("required attribute `{name}` is missing")))
    }

    fn f64_of(&self, owner: Owner, n: Node, name: &str, v: &str) -> Result<f64> {
        let x: f64 = v.trim().parse().map_err(|_| self.err(owner, n, format!("attribute `{name}` = {v:?} is not a number")))?;
        if !x.is_finite() {
            return Err(self.err(owner, n, format!("attribute `{name}` = {v:?} is not finite")));
        }
        Ok(x)
    }

    pub fn num(&self, owner: Owner, n: Node, name: &str) -> Result<f64> {
        let v = self.req(owner, n, name)?;
        self.f64_of(owner, n, name, v)
    }

    pub fn num_or(&self, owner: Owner, n: Node, name: &str, default: f64) -> Result<f64> {
        match n.attribute(name) {
            Some(v) => self.f64_of(owner, n, name, v),
            None => Ok(default),
        }
    }

    pub fn int(&self, owner: Owner, n: Node, name: &str) -> Result<i32> {
        let v = self.req(owner, n, name)?;
        let t = v.trim();
        // Some writers print lane ids as floats ("-1.0").
        if let Ok(i) = t.parse::<i32>() {
            return Ok(i);
        }
        match t.parse::<f64>() {
            Ok(x) if x.is_finite() && x.fract() == 0.0 && x.abs() <= i32::MAX as f64 => Ok(x as i32),
            _ => Err(self.err(owner, n, format!("attribute `{name}` = {v:?} is not an integer"))),
        }
    }

    pub fn string(&self, owner: Owner, n: Node, name: &str) -> Result<String> {
        Ok(self.req(owner, n, name)?.trim().to_string())
    }
}

fn elements<'a, 'i>(n: Node<'a, 'i>) -> impl Iterator<Item = Node<'a, 'i>> {
    n.children().filter(|c| c.is_element())
}

fn child<'a, 'i>(n: Node<'a, 'i>, name: &str) -> Option<Node<'a, 'i>> {
    elements(n).find(|c| c.tag_name().name() == name)
}

fn children_named<'a, 'i: 'a>(n: Node<'a, 'i>, name: &'a str) -> impl Iterator<Item = Node<'a, 'i>> + 'a {
    elements(n).filter(move |c| c.tag_name().name() == name)
}

/// Numeric id for [`crate::map::LaneSpec::road_id`] / junction source ids:
/// the id itself when it is an integer, else `1e9 + index`.
fn numeric_id(id: &str, index: usize) -> i64 {
    id.trim().parse::<i64>().unwrap_or(1_000_000_000 + index as i64)
}

/// Maps an OpenDRIVE lane type onto [`LaneType`] (case-insensitive).
///
/// `driving`, `entry`, `exit`, `onRamp`, `offRamp`, `connectingRamp` and
/// `bidirectional` carry traffic; `stop` (a hard shoulder) is a shoulder;
/// `border`, `median`, `curb` and `restricted` are [`LaneType::Border`];
/// everything else (`none`, `special1..3`, `tram`, `rail`, `bus`, `taxi`,
/// `HOV`, `roadWorks`, unknown) is [`LaneType::Other`].
pub(crate) fn lane_type(t: &str) -> LaneType {
    match t.trim().to_ascii_lowercase().as_str() {
        "driving" | "entry" | "exit" | "onramp" | "offramp" | "connectingramp" | "bidirectional" => LaneType::Driving,
        "sidewalk" => LaneType::Sidewalk,
        "shoulder" | "stop" => LaneType::Shoulder,
        "parking" => LaneType::Parking,
        "biking" => LaneType::Biking,
        "border" | "median" | "curb" | "restricted" => LaneType::Border,
        _ => LaneType::Other,
    }
}

fn speed_mps(max: f64, unit: Option<&str>) -> f64 {
    match unit.map(|u| u.trim().to_ascii_lowercase()) {
        Some(u) if u == "mph" => max * 0.447_04,
        Some(u) if u == "km/h" || u == "kmh" => max / 3.6,
        _ => max,
    }
}

fn orientation(v: Option<&str>) -> Orientation {
    match v.map(str::trim) {
        Some("+") => Orientation::Plus,
        Some("-") => Orientation::Minus,
        _ => Orientation::Both,
    }
}

fn contact(v: Option<&str>) -> Option<Contact> {
    match v.map(|s| s.trim().to_ascii_lowercase()) {
        Some(s) if s == "start" => Some(Contact::Start),
        Some(s) if s == "end" => Some(Contact::End),
        _ => None,
    }
}

/// Parses a whole document.
pub(crate) fn parse(file: &str, xml: &str) -> Result<RawDoc> {
    let doc = Document::parse(xml).map_err(|e| SimError::map(file, format!("malformed XML: {e}")))?;
    let breaks = xml.bytes().enumerate().filter(|(_, b)| *b == b'\n').map(|(i, _)| i).collect();
    let ctx = Ctx { file, breaks };
    let root = doc.root_element();
    if root.tag_name().name() != "OpenDRIVE" {
        return Err(SimError::map(file, format!("root element is <{}>, not <OpenDRIVE>", root.tag_name().name())));
    }
    let mut out = RawDoc::default();
    for n in elements(root) {
        match n.tag_name().name() {
            "road" => {
                let idx = out.roads.len();
                let road = parse_road(&ctx, n, idx)?;
                out.signal_count += road.signals.len();
                if out.road_index.insert(road.id.clone(), idx).is_some() {
                    return Err(ctx.err(Owner::Road(&road.id), n, "duplicate road id"));
                }
                out.roads.push(road);
            }
            "junction" => {
                let idx = out.junctions.len();
                let j = parse_junction(&ctx, n, idx)?;
                if out.junction_index.insert(j.id.clone(), idx).is_some() {
                    return Err(ctx.err(Owner::Junction(&j.id), n, "duplicate junction id"));
                }
                out.junctions.push(j);
            }
            "controller" => {
                let id = ctx.string(Owner::Top("controller"), n, "id")?;
                let mut signals = Vec::new();
                for c in children_named(n, "control") {
                    signals.push(ctx.string(Owner::Controller(&id), c, "signalId")?);
                }
                out.controllers.push(RawController { id, signals });
            }
            _ => {}
        }
    }
    if out.roads.is_empty() {
        return Err(SimError::map(file, "the file has no <road>"));
    }
    Ok(out)
}

fn parse_link(ctx: &Ctx, owner: Owner, n: Node) -> Result<Link> {
    let kind = match ctx.req(owner, n, "elementType")?.trim() {
        "road" => ElemKind::Road,
        "junction" => ElemKind::Junction,
        other => return Err(ctx.err(owner, n, format!("elementType {other:?} is neither road nor junction"))),
    };
    Ok(Link { kind, id: ctx.string(owner, n, "elementId")?, contact: contact(n.attribute("contactPoint")), line: ctx.line(n) })
}

fn cubic(ctx: &Ctx, owner: Owner, n: Node, s_attr: &str, base: f64) -> Result<Cubic> {
    let s0 = base + ctx.num(owner, n, s_attr)?;
    Ok(Cubic {
        s0,
        a: ctx.num(owner, n, "a")?,
        b: ctx.num_or(owner, n, "b", 0.0)?,
        c: ctx.num_or(owner, n, "c", 0.0)?,
        d: ctx.num_or(owner, n, "d", 0.0)?,
    })
}

fn parse_geometry(ctx: &Ctx, owner: Owner, g: Node) -> Result<Geometry> {
    let s0 = ctx.num(owner, g, "s")?;
    let x = ctx.num(owner, g, "x")?;
    let y = ctx.num(owner, g, "y")?;
    let hdg = ctx.num(owner, g, "hdg")?;
    let length = ctx.num(owner, g, "length")?;
    if x.abs() > MAX_COORD_M || y.abs() > MAX_COORD_M {
        return Err(ctx.err(owner, g, format!("start ({x}, {y}) is over 1000 km from the origin")));
    }
    if !(0.0..=MAX_LENGTH_M).contains(&length) {
        return Err(ctx.err(owner, g, format!("length {length} m is outside [0, {MAX_LENGTH_M}]")));
    }
    if !(-MAX_LENGTH_M..=MAX_LENGTH_M).contains(&s0) {
        return Err(ctx.err(owner, g, format!("s = {s0} is out of range")));
    }
    let Some(shape) = elements(g).find(|c| {
        matches!(c.tag_name().name(), "line" | "arc" | "spiral" | "poly3" | "paramPoly3")
    }) else {
        return Err(ctx.err(owner, g, "no <line>, <arc>, <spiral>, <poly3> or <paramPoly3> inside"));
    };
    let max_k = 1.0e3;
    let curv = |name: &str| -> Result<f64> {
        let k = ctx.num(owner, shape, name)?;
        if k.abs() > max_k {
            return Err(ctx.err(owner, shape, format!("{name} = {k} 1/m is beyond {max_k}")));
        }
        Ok(k)
    };
    let curv_len = |name: &str| -> Result<f64> {
        let k = curv(name)?;
        if k.abs() * length > MAX_TURN_RAD {
            return Err(ctx.err(owner, shape, format!("{name} = {k} 1/m over {length} m turns by more than {MAX_TURN_RAD} rad")));
        }
        Ok(k)
    };
    let geom = match shape.tag_name().name() {
        "line" => Geometry::line(s0, x, y, hdg, length),
        "arc" => Geometry::arc(s0, x, y, hdg, length, curv_len("curvature")?),
        "spiral" => Geometry::spiral(s0, x, y, hdg, length, curv_len("curvStart")?, curv_len("curvEnd")?),
        "poly3" => {
            let c = [ctx.num(owner, shape, "a")?, ctx.num(owner, shape, "b")?, ctx.num(owner, shape, "c")?, ctx.num(owner, shape, "d")?];
            Geometry::poly3(s0, x, y, hdg, length, c)
        }
        _ => {
            let mut u = [0.0; 4];
            let mut v = [0.0; 4];
            for (i, k) in ["a", "b", "c", "d"].iter().enumerate() {
                u[i] = ctx.num(owner, shape, &format!("{k}U"))?;
                v[i] = ctx.num(owner, shape, &format!("{k}V"))?;
            }
            let normalized = match shape.attribute("pRange").map(str::trim) {
                None | Some("normalized") => true,
                Some("arcLength") => false,
                Some(other) => return Err(ctx.err(owner, shape, format!("pRange {other:?} is neither arcLength nor normalized"))),
            };
            Geometry::param_poly3(s0, x, y, hdg, length, u, v, normalized)
        }
    };
    let ratio = geom.length_ratio();
    if length > 0.1 && !(ratio.is_finite() && (ratio - 1.0).abs() <= PARAM_LENGTH_TOL) {
        return Err(ctx.err(owner, shape, format!(
            "the curve is {:.3} m long but the geometry's length is {length} m", ratio * length)));
    }
    Ok(geom)
}

fn parse_validity(ctx: &Ctx, owner: Owner, n: Node) -> Result<Vec<(i32, i32)>> {
    let mut v = Vec::new();
    for c in children_named(n, "validity") {
        v.push((ctx.int(owner, c, "fromLane")?, ctx.int(owner, c, "toLane")?));
    }
    Ok(v)
}

fn parse_road(ctx: &Ctx, n: Node, idx: usize) -> Result<RawRoad> {
    let id = ctx.string(Owner::Top("road"), n, "id")?;
    let owner = Owner::Road(&id);
    let length = ctx.num(owner, n, "length")?;
    if !(length > 0.0 && length <= MAX_LENGTH_M) {
        return Err(ctx.err(owner, n, format!("length {length} m is outside (0, {MAX_LENGTH_M}]")));
    }
    let junction = n.attribute("junction").map(str::trim).filter(|j| *j != "-1" && !j.is_empty()).map(String::from);
    let lht = n.attribute("rule").is_some_and(|r| r.trim().eq_ignore_ascii_case("LHT"));
    let (mut pred, mut succ) = (None, None);
    if let Some(link) = child(n, "link") {
        if let Some(p) = child(link, "predecessor") {
            pred = Some(parse_link(ctx, owner, p)?);
        }
        if let Some(s) = child(link, "successor") {
            succ = Some(parse_link(ctx, owner, s)?);
        }
    }
    let mut speed = Vec::new();
    for t in children_named(n, "type") {
        let s = ctx.num(owner, t, "s")?;
        if let Some(sp) = child(t, "speed") {
            // `max` may be "no limit" / "undefined".
            if let Some(Ok(max)) = sp.attribute("max").map(|m| m.trim().parse::<f64>()) {
                if max.is_finite() && max > 0.0 {
                    speed.push((s, speed_mps(max, sp.attribute("unit"))));
                }
            }
        }
    }
    speed.sort_by(|a, b| a.0.total_cmp(&b.0));

    let plan = child(n, "planView").ok_or_else(|| ctx.err(owner, n, "no <planView>"))?;
    let mut geoms = Vec::new();
    for g in children_named(plan, "geometry") {
        geoms.push(parse_geometry(ctx, owner, g)?);
    }
    if geoms.is_empty() {
        return Err(ctx.err(owner, plan, "no <geometry>"));
    }
    geoms.sort_by(|a, b| a.s0.total_cmp(&b.s0));

    let lanes = child(n, "lanes").ok_or_else(|| ctx.err(owner, n, "no <lanes>"))?;
    let mut lane_offsets = Vec::new();
    for o in children_named(lanes, "laneOffset") {
        lane_offsets.push(cubic(ctx, owner, o, "s", 0.0)?);
    }
    lane_offsets.sort_by(|a, b| a.s0.total_cmp(&b.s0));
    let mut sections = Vec::new();
    for (k, sec) in children_named(lanes, "laneSection").enumerate() {
        sections.push(parse_section(ctx, &id, sec, k)?);
    }
    if sections.is_empty() {
        return Err(ctx.err(owner, lanes, "no <laneSection>"));
    }
    sections.sort_by(|a, b| a.s.total_cmp(&b.s));
    if let Some(sec) = sections.iter().find(|s| s.s < -1e-6 || s.s > length + 1e-3) {
        return Err(SimError::map(format!("{}: {owner}", ctx.file), format!(
            "<laneSection> at line {}: s = {} is outside the road (length {length} m)", sec.line, sec.s)));
    }

    let (mut signals, mut signal_refs) = (Vec::new(), Vec::new());
    if let Some(sig) = child(n, "signals") {
        for s in children_named(sig, "signal") {
            signals.push(RawSignal {
                id: ctx.string(owner, s, "id")?,
                s: ctx.num(owner, s, "s")?,
                t: ctx.num(owner, s, "t")?,
                orientation: orientation(s.attribute("orientation")),
                kind: s.attribute("type").unwrap_or("").trim().to_string(),
                validity: parse_validity(ctx, owner, s)?,
            });
        }
        for s in children_named(sig, "signalReference") {
            signal_refs.push(RawSignalRef {
                id: ctx.string(owner, s, "id")?,
                s: ctx.num(owner, s, "s")?,
                orientation: orientation(s.attribute("orientation")),
                validity: parse_validity(ctx, owner, s)?,
            });
        }
    }

    Ok(RawRoad {
        num_id: numeric_id(&id, idx),
        id,
        length,
        junction,
        pred,
        succ,
        lht,
        refline: RefLine { geoms },
        lane_offsets,
        sections,
        speed,
        signals,
        signal_refs,
        line: ctx.line(n),
    })
}

fn parse_marks(ctx: &Ctx, owner: Owner, lane: Node, base: f64) -> Result<Vec<(f64, MarkRaw)>> {
    let mut marks = Vec::new();
    for m in children_named(lane, "roadMark") {
        let s = base + ctx.num(owner, m, "sOffset")?;
        let t = ctx.req(owner, m, "type")?;
        marks.push((s, MarkRaw::from_type(t)));
    }
    marks.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(marks)
}

fn parse_section(ctx: &Ctx, road: &str, sec: Node, k: usize) -> Result<RawSection> {
    let owner = Owner::Section(road, k);
    let s = ctx.num(owner, sec, "s")?;
    let single_side = sec.attribute("singleSide").is_some_and(|v| v.trim() == "true" || v.trim() == "1");
    let mut out = RawSection { s, single_side, left: Vec::new(), right: Vec::new(), center_marks: Vec::new(), line: ctx.line(sec) };
    for side in elements(sec) {
        let name = side.tag_name().name();
        if !matches!(name, "left" | "center" | "right") {
            continue;
        }
        for l in children_named(side, "lane") {
            let id = ctx.int(owner, l, "id")?;
            let lowner = Owner::Lane(road, k, id);
            let ok = match name {
                "left" => id > 0,
                "right" => id < 0,
                _ => id == 0,
            };
            if !ok {
                return Err(ctx.err(lowner, l, format!("lane id {id} does not belong in <{name}>")));
            }
            if name == "center" {
                out.center_marks = parse_marks(ctx, lowner, l, s)?;
                continue;
            }
            let kind = lane_type(ctx.req(lowner, l, "type")?);
            let mut widths = Vec::new();
            for w in children_named(l, "width") {
                widths.push(cubic(ctx, lowner, w, "sOffset", s)?);
            }
            let mut borders = Vec::new();
            for w in children_named(l, "border") {
                borders.push(cubic(ctx, lowner, w, "sOffset", s)?);
            }
            if widths.is_empty() && borders.is_empty() {
                return Err(ctx.err(lowner, l, "lane has neither <width> nor <border>"));
            }
            widths.sort_by(|a, b| a.s0.total_cmp(&b.s0));
            borders.sort_by(|a, b| a.s0.total_cmp(&b.s0));
            let (mut pred, mut succ) = (Vec::new(), Vec::new());
            if let Some(link) = child(l, "link") {
                for p in children_named(link, "predecessor") {
                    pred.push(ctx.int(lowner, p, "id")?);
                }
                for p in children_named(link, "successor") {
                    succ.push(ctx.int(lowner, p, "id")?);
                }
            }
            let mut speed = Vec::new();
            for sp in children_named(l, "speed") {
                let so = s + ctx.num(lowner, sp, "sOffset")?;
                let max = ctx.num(lowner, sp, "max")?;
                if max > 0.0 {
                    speed.push((so, speed_mps(max, sp.attribute("unit"))));
                }
            }
            let marks = parse_marks(ctx, lowner, l, s)?;
            let lane = RawLane { id, kind, widths, borders, marks, pred, succ, speed, line: ctx.line(l) };
            if name == "left" {
                out.left.push(lane);
            } else {
                out.right.push(lane);
            }
        }
    }
    if out.left.len() + out.right.len() > MAX_LANES_PER_SECTION {
        return Err(ctx.err(owner, sec, format!(
            "{} lanes in one lane section (at most {MAX_LANES_PER_SECTION})", out.left.len() + out.right.len())));
    }
    out.left.sort_by_key(|l| l.id);
    out.right.sort_by_key(|l| -l.id);
    for v in [&out.left, &out.right] {
        if let Some(w) = v.windows(2).find(|w| w[0].id == w[1].id) {
            return Err(SimError::map(format!("{}: {owner}", ctx.file), format!("<lane> at line {}: duplicate lane id {}", w[1].line, w[1].id)));
        }
    }
    Ok(out)
}

fn parse_junction(ctx: &Ctx, n: Node, idx: usize) -> Result<RawJunction> {
    let id = ctx.string(Owner::Top("junction"), n, "id")?;
    let mut connections = Vec::new();
    for c in children_named(n, "connection") {
        let cid = c.attribute("id").unwrap_or("?").trim().to_string();
        let cowner = Owner::Connection(&id, &cid);
        let incoming = ctx.string(cowner, c, "incomingRoad")?;
        let connecting = match c.attribute("connectingRoad").or(c.attribute("linkedRoad")) {
            Some(r) => r.trim().to_string(),
            None => return Err(ctx.err(cowner, c, "required attribute `connectingRoad` is missing")),
        };
        let mut lane_links = Vec::new();
        for l in children_named(c, "laneLink") {
            lane_links.push((ctx.int(cowner, l, "from")?, ctx.int(cowner, l, "to")?));
        }
        connections.push(RawConnection {
            id: cid,
            incoming,
            connecting,
            contact: contact(c.attribute("contactPoint")),
            lane_links,
            line: ctx.line(c),
        });
    }
    Ok(RawJunction { num_id: numeric_id(&id, idx), id, connections })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lane_types_map() {
        assert_eq!(lane_type("driving"), LaneType::Driving);
        assert_eq!(lane_type("onRamp"), LaneType::Driving);
        assert_eq!(lane_type("offramp"), LaneType::Driving);
        assert_eq!(lane_type("bidirectional"), LaneType::Driving);
        assert_eq!(lane_type("entry"), LaneType::Driving);
        assert_eq!(lane_type("exit"), LaneType::Driving);
        assert_eq!(lane_type("sidewalk"), LaneType::Sidewalk);
        assert_eq!(lane_type("shoulder"), LaneType::Shoulder);
        assert_eq!(lane_type("parking"), LaneType::Parking);
        assert_eq!(lane_type("biking"), LaneType::Biking);
        for t in ["border", "median", "curb", "restricted"] {
            assert_eq!(lane_type(t), LaneType::Border, "{t}");
        }
        for t in ["none", "special1", "tram", "rail", "whatever"] {
            assert_eq!(lane_type(t), LaneType::Other, "{t}");
        }
    }

    #[test]
    fn mark_types_map() {
        use Line::*;
        assert_eq!(MarkRaw::from_type("solid"), MarkRaw::Single(Solid));
        assert_eq!(MarkRaw::from_type("broken"), MarkRaw::Single(Broken));
        assert_eq!(MarkRaw::from_type("solid solid"), MarkRaw::Double(Solid, Solid));
        assert_eq!(MarkRaw::from_type("solid broken"), MarkRaw::Double(Solid, Broken));
        assert_eq!(MarkRaw::from_type("broken solid"), MarkRaw::Double(Broken, Solid));
        assert_eq!(MarkRaw::from_type("broken broken"), MarkRaw::Double(Broken, Broken));
        assert_eq!(MarkRaw::from_type("botts dots"), MarkRaw::Single(Broken));
        assert_eq!(MarkRaw::from_type("curb"), MarkRaw::Single(Solid));
        assert_eq!(MarkRaw::from_type("none"), MarkRaw::None);
        assert_eq!(MarkRaw::from_type("edge"), MarkRaw::None);
    }

    #[test]
    fn speed_units() {
        assert!((speed_mps(36.0, Some("km/h")) - 10.0).abs() < 1e-12);
        assert!((speed_mps(25.0, Some("mph")) - 11.176).abs() < 1e-9);
        assert_eq!(speed_mps(7.0, None), 7.0);
    }
}
