//! SVG pictures of a scene, its candidate and chosen trajectories and an executed run.
//!
//! ```no_run
//! # use rstp_proto::{picture::{Picture, TrajStyle}, Scene, Trajectory};
//! # fn demo(scene: &Scene, candidates: &[Trajectory], chosen: &Trajectory) -> Result<(), Box<dyn std::error::Error>> {
//! let mut pic = Picture::new(scene);
//! pic.title("SS: plan").obstacle_ghosts(&[1.0, 2.0, 3.0]);
//! for c in candidates {
//!     pic.trajectory(c, TrajStyle::Candidate, Some("candidates"));
//! }
//! pic.trajectory(chosen, TrajStyle::Chosen, Some("chosen"));
//! pic.save(std::path::Path::new("plan.svg"))?;
//! # Ok(()) }
//! ```
//!
//! The picture is plain SVG 1.1 text (no scripts, no external resources). The world frame has y up:
//! world coordinates are flipped and scaled when the SVG is written (rather than with a `scale(1,-1)`
//! group transform, so text stays upright and stroke widths are in pixels). Elements carry a
//! `class` (`obstacle`, `moving-obstacle`, `ghost`, `traj traj-chosen`, `footprint`, `marker`,
//! `goal`, `start`, …) so tests and scripts can find them.
//!
//! Candidates are thin and faint, the chosen trajectory bold, the executed path red; parts driven
//! in reverse (negative `v`, or for bare poses a displacement against the heading) are dashed.
//!
//! PNG output is not built in: an SVG rasteriser (`resvg` with text support) costs more build time
//! than it is worth here; [`Picture::save`] says so for `.png`. Convert with
//! `rsvg-convert -o out.png out.svg` (Debian `librsvg2-bin`).

use crate::geometry::box_corners;
use crate::pose::Pose;
use crate::scene::{MovingBox, Scene};
use crate::trajectory::Trajectory;
use crate::vehicle::Vehicle;
use std::fmt::Write as _;
use std::path::Path;

/// Why a picture could not be saved.
#[derive(Debug, thiserror::Error)]
pub enum PictureError {
    #[error("cannot write picture {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error(
        "picture {path}: PNG output is not built in; save it as .svg and convert it \
         (e.g. `rsvg-convert -o picture.png picture.svg`, Debian package librsvg2-bin)"
    )]
    PngUnsupported { path: String },
    #[error("picture {path}: unknown picture format {ext:?} (use a .svg file name)")]
    UnknownFormat { path: String, ext: String },
}

/// How a trajectory or a pose path is drawn.
#[derive(Debug, Clone, PartialEq)]
pub enum TrajStyle {
    /// One of many sampled candidates: thin, faint.
    Candidate,
    /// The trajectory the planner picked: bold.
    Chosen,
    /// What the car actually drove.
    Executed,
    /// A reference (e.g. the paper's, or a baseline planner's).
    Reference,
    /// Anything else: an SVG colour, a stroke width in pixels and an opacity in [0, 1].
    Custom { color: String, width: f64, opacity: f64 },
}

impl TrajStyle {
    /// (colour, stroke width in px, opacity).
    fn stroke(&self) -> (&str, f64, f64) {
        match self {
            TrajStyle::Candidate => ("#5b7fa6", 1.0, 0.3),
            TrajStyle::Chosen => ("#0b3dbd", 3.2, 1.0),
            TrajStyle::Executed => ("#d62728", 2.2, 0.9),
            TrajStyle::Reference => ("#ff8c00", 1.8, 0.9),
            TrajStyle::Custom { color, width, opacity } => (color.as_str(), *width, *opacity),
        }
    }

    fn class(&self) -> &'static str {
        match self {
            TrajStyle::Candidate => "traj traj-candidate",
            TrajStyle::Chosen => "traj traj-chosen",
            TrajStyle::Executed => "traj traj-executed",
            TrajStyle::Reference => "traj traj-reference",
            TrajStyle::Custom { .. } => "traj traj-custom",
        }
    }

    /// Whether the end points get a dot (not for the many faint candidates).
    fn marks_ends(&self) -> bool {
        !matches!(self, TrajStyle::Candidate)
    }
}

const OBSTACLE_FILL: &str = "#9e9e9e";
const OBSTACLE_STROKE: &str = "#5f5f5f";
const MOVING_COLOR: &str = "#c51b7d";
const GOAL_COLOR: &str = "#1a9641";
const START_COLOR: &str = "#6a3d9a";
const BOUNDS_COLOR: &str = "#333333";
const GRID_COLOR: &str = "#e4e4e4";
const DASH: &str = "7 4";

/// Pixel margins around the plot and the width of the legend column.
const MARGIN_LEFT: f64 = 48.0;
const MARGIN_RIGHT: f64 = 16.0;
const MARGIN_BOTTOM: f64 = 40.0;
const TITLE_BAND: f64 = 34.0;
const LEGEND_WIDTH: f64 = 190.0;

#[derive(Debug, Clone)]
struct Stroke {
    color: String,
    width: f64,
    opacity: f64,
    dashed: bool,
}

#[derive(Debug, Clone)]
enum Item {
    Polygon { class: &'static str, pts: Vec<[f64; 2]>, fill: Option<(String, f64)>, stroke: Stroke },
    Polyline { class: &'static str, gear: &'static str, pts: Vec<[f64; 2]>, stroke: Stroke },
    /// A dot of `r` pixels at a world point.
    Dot { class: &'static str, at: [f64; 2], r: f64, color: String },
    /// A cross of `size` pixels at a world point.
    Cross { class: &'static str, at: [f64; 2], size: f64, color: String },
    /// Text anchored at a world point, shifted by (dx, dy) pixels.
    Text { class: &'static str, at: [f64; 2], dx: f64, dy: f64, text: String, color: String, size: f64, anchor: &'static str },
}

#[derive(Debug, Clone)]
enum Swatch {
    Line(Stroke),
    Fill { fill: String, opacity: f64, stroke: String, dashed: bool },
    Cross(String),
}

#[derive(Debug, Clone)]
struct LegendEntry {
    label: String,
    swatch: Swatch,
}

/// An SVG picture of a scene, built up with the methods below and written with
/// [`Picture::to_svg`] / [`Picture::save`].
#[derive(Debug, Clone)]
pub struct Picture {
    /// World window shown: [x_min, y_min, x_max, y_max].
    view: [f64; 4],
    vehicle: Vehicle,
    boxes: Vec<MovingBox>,
    /// Map, bounds and moving boxes: under everything else.
    base: Vec<Item>,
    /// What the caller added, in order.
    layers: Vec<Item>,
    /// Start and goal: on top.
    top: Vec<Item>,
    legend: Vec<LegendEntry>,
    title: Option<String>,
    reverse_drawn: bool,
}

fn finite(p: &[f64; 2]) -> bool {
    p[0].is_finite() && p[1].is_finite()
}

/// XML-escape text and attribute values.
fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            c if (c as u32) < 0x20 && c != '\n' && c != '\t' => {}
            c => out.push(c),
        }
    }
    out
}

/// Split a path into maximal runs of one gear, `true` for reverse. Points whose gear is `None`
/// (standing still) continue the current run. Consecutive runs share their junction point so the
/// drawn line has no gap.
fn gear_runs(pts: &[[f64; 2]], gears: &[Option<bool>]) -> Vec<(bool, Vec<[f64; 2]>)> {
    let mut runs: Vec<(bool, Vec<[f64; 2]>)> = Vec::new();
    let first = gears.iter().flatten().next().copied().unwrap_or(false);
    let mut current = first;
    let mut run: Vec<[f64; 2]> = Vec::new();
    for (p, g) in pts.iter().zip(gears) {
        let g = g.unwrap_or(current);
        if g != current && !run.is_empty() {
            let last = run[run.len() - 1];
            runs.push((current, std::mem::take(&mut run)));
            run.push(last);
        }
        current = g;
        run.push(*p);
    }
    if run.len() >= 2 || (runs.is_empty() && !run.is_empty()) {
        runs.push((current, run));
    }
    runs
}

impl Picture {
    /// A picture of the scene: the map polygons (grey), the planning bounds (dashed frame), the
    /// moving obstacles where they start (with an arrow along their motion), the start pose if the
    /// scene has one and the goal pose (the car's outline and a heading arrow).
    pub fn new(scene: &Scene) -> Self {
        let b = scene.bounds;
        let mut view = [b.x_min, b.y_min, b.x_max, b.y_max];
        // Show map obstacles near the bounds too, but not a whole huge map.
        let reach = [b.x_min - 1.0, b.y_min - 1.0, b.x_max + 1.0, b.y_max + 1.0];
        for p in scene.map.polygons.iter().flatten().filter(|p| finite(p)) {
            let (x, y) = (p[0].clamp(reach[0], reach[2]), p[1].clamp(reach[1], reach[3]));
            view = [view[0].min(x), view[1].min(y), view[2].max(x), view[3].max(y)];
        }
        for pose in [Some(scene.goal), scene.start].into_iter().flatten().filter(Pose::is_finite) {
            view = [view[0].min(pose.x), view[1].min(pose.y), view[2].max(pose.x), view[3].max(pose.y)];
        }
        let pad = 0.2;
        view = [view[0] - pad, view[1] - pad, view[2] + pad, view[3] + pad];
        if !view.iter().all(|v| v.is_finite()) || view[2] - view[0] <= 0.0 || view[3] - view[1] <= 0.0 {
            view = [-1.0, -1.0, 1.0, 1.0];
        }
        let mut pic = Picture {
            view,
            vehicle: scene.vehicle.clone(),
            boxes: scene.obstacles.clone(),
            base: Vec::new(),
            layers: Vec::new(),
            top: Vec::new(),
            legend: Vec::new(),
            title: None,
            reverse_drawn: false,
        };
        let outline = Stroke { color: OBSTACLE_STROKE.into(), width: 0.8, opacity: 1.0, dashed: false };
        for poly in &scene.map.polygons {
            pic.base.push(Item::Polygon {
                class: "obstacle",
                pts: poly.clone(),
                fill: Some((OBSTACLE_FILL.into(), 1.0)),
                stroke: outline.clone(),
            });
        }
        pic.add_legend(
            "static obstacle",
            Swatch::Fill { fill: OBSTACLE_FILL.into(), opacity: 1.0, stroke: OBSTACLE_STROKE.into(), dashed: false },
        );
        let frame = Stroke { color: BOUNDS_COLOR.into(), width: 1.2, opacity: 0.8, dashed: true };
        pic.base.push(Item::Polygon {
            class: "bounds",
            pts: vec![[b.x_min, b.y_min], [b.x_max, b.y_min], [b.x_max, b.y_max], [b.x_min, b.y_max]],
            fill: None,
            stroke: frame,
        });
        pic.add_legend(
            "planning bounds",
            Swatch::Fill { fill: "none".into(), opacity: 0.0, stroke: BOUNDS_COLOR.into(), dashed: true },
        );
        for (i, o) in scene.obstacles.iter().enumerate() {
            let c = Pose::new(o.x, o.y, o.yaw);
            pic.base.push(Item::Polygon {
                class: "moving-obstacle",
                pts: box_corners(&c, o.length, o.width).to_vec(),
                fill: Some((MOVING_COLOR.into(), 0.45)),
                stroke: Stroke { color: MOVING_COLOR.into(), width: 1.5, opacity: 1.0, dashed: false },
            });
            if o.speed > 0.0 && o.t_end > o.t_start {
                let end = o.pose_at(o.t_end);
                let len = (o.speed * (o.t_end - o.t_start)).min(o.length.max(0.3));
                pic.base.extend(Self::arrow("moving-obstacle-arrow", &c, len, MOVING_COLOR, 1.5));
                pic.base.push(Item::Text {
                    class: "moving-obstacle-label",
                    at: [o.x, o.y + o.radius()],
                    dx: 0.0,
                    dy: -4.0,
                    anchor: "middle",
                    text: format!("box {} ({:.1} m/s to ({:.1}, {:.1}))", i + 1, o.speed, end.x, end.y),
                    color: MOVING_COLOR.into(),
                    size: 10.0,
                });
            }
        }
        if !scene.obstacles.is_empty() {
            pic.add_legend(
                "moving obstacle (t=0)",
                Swatch::Fill { fill: MOVING_COLOR.into(), opacity: 0.45, stroke: MOVING_COLOR.into(), dashed: false },
            );
        }
        if let Some(start) = scene.start {
            pic.pose_glyph(&start, START_COLOR, "start");
            pic.add_legend(
                "start",
                Swatch::Line(Stroke { color: START_COLOR.into(), width: 2.0, opacity: 1.0, dashed: false }),
            );
        }
        pic.pose_glyph(&scene.goal, GOAL_COLOR, "goal");
        pic.add_legend("goal", Swatch::Line(Stroke { color: GOAL_COLOR.into(), width: 2.0, opacity: 1.0, dashed: false }));
        pic
    }

    /// Show the world window [x_min, y_min, x_max, y_max] instead of the default (the bounds plus
    /// nearby map obstacles). Ignored unless finite and non-empty.
    pub fn view(&mut self, window: [f64; 4]) -> &mut Self {
        if window.iter().all(|v| v.is_finite()) && window[2] > window[0] && window[3] > window[1] {
            self.view = window;
        }
        self
    }

    fn add_legend(&mut self, label: &str, swatch: Swatch) {
        if !self.legend.iter().any(|e| e.label == label) {
            self.legend.push(LegendEntry { label: label.to_string(), swatch });
        }
    }

    /// An arrow from `pose` along its heading, `len` metres long: a shaft and a filled head.
    fn arrow(class: &'static str, pose: &Pose, len: f64, color: &str, width: f64) -> [Item; 2] {
        let (s, c) = pose.yaw.sin_cos();
        let tip = [pose.x + len * c, pose.y + len * s];
        let head = (0.25 * len).min(0.08);
        let back = [tip[0] - head * c, tip[1] - head * s];
        let side = [-s * head * 0.5, c * head * 0.5];
        let stroke = Stroke { color: color.into(), width, opacity: 1.0, dashed: false };
        let shaft = Item::Polyline { class, gear: "forward", pts: vec![[pose.x, pose.y], back], stroke: stroke.clone() };
        let tri = Item::Polygon {
            class,
            pts: vec![tip, [back[0] + side[0], back[1] + side[1]], [back[0] - side[0], back[1] - side[1]]],
            fill: Some((color.into(), 1.0)),
            stroke,
        };
        [shaft, tri]
    }

    /// The car's outline at `pose`, a heading arrow and a label, on top of everything.
    fn pose_glyph(&mut self, pose: &Pose, color: &str, class: &'static str) {
        if !pose.is_finite() {
            return;
        }
        let fp = self.vehicle.footprint(pose);
        let below = fp.iter().map(|p| p[1]).fold(f64::INFINITY, f64::min);
        let centre = self.vehicle.footprint_center(pose);
        self.top.push(Item::Polygon {
            class,
            pts: fp.to_vec(),
            fill: Some((color.into(), 0.12)),
            stroke: Stroke { color: color.into(), width: 2.0, opacity: 1.0, dashed: false },
        });
        let len = self.vehicle.length().max(0.2);
        self.top.extend(Self::arrow(class, pose, len, color, 1.6));
        self.top.push(Item::Text {
            class,
            at: [centre.x, below],
            dx: 0.0,
            dy: 13.0,
            anchor: "middle",
            text: class.to_string(),
            color: color.into(),
            size: 12.0,
        });
    }

    /// Each moving box at each of the `times` (s), increasingly transparent with time, labelled
    /// `t=1.0s`.
    pub fn obstacle_ghosts(&mut self, times: &[f64]) -> &mut Self {
        let times: Vec<f64> = times.iter().copied().filter(|t| t.is_finite()).collect();
        let n = times.len().max(1) as f64;
        let boxes = self.boxes.clone();
        for o in &boxes {
            for (k, &t) in times.iter().enumerate() {
                let opacity = 0.55 - 0.45 * (k as f64 / n);
                let c = o.pose_at(t);
                self.layers.push(Item::Polygon {
                    class: "ghost",
                    pts: box_corners(&c, o.length, o.width).to_vec(),
                    fill: Some((MOVING_COLOR.into(), 0.5 * opacity)),
                    stroke: Stroke { color: MOVING_COLOR.into(), width: 1.0, opacity, dashed: false },
                });
                self.layers.push(Item::Text {
                    class: "ghost-label",
                    at: [c.x, c.y],
                    dx: 0.0,
                    dy: 4.0,
                    anchor: "middle",
                    text: format!("t={t:.1}s"),
                    color: MOVING_COLOR.into(),
                    size: 9.0,
                });
            }
        }
        if !boxes.is_empty() && !times.is_empty() {
            self.add_legend(
                "moving obstacle later",
                Swatch::Fill { fill: MOVING_COLOR.into(), opacity: 0.15, stroke: MOVING_COLOR.into(), dashed: false },
            );
        }
        self
    }

    fn path(&mut self, pts: &[[f64; 2]], gears: &[Option<bool>], style: &TrajStyle, label: Option<&str>) {
        let (color, width, opacity) = style.stroke();
        let (color, width, opacity) = (color.to_string(), width.max(0.0), opacity.clamp(0.0, 1.0));
        let kept: Vec<([f64; 2], Option<bool>)> =
            pts.iter().zip(gears).filter(|(p, _)| finite(p)).map(|(p, g)| (*p, *g)).collect();
        let (pts, gears): (Vec<_>, Vec<_>) = kept.into_iter().unzip();
        for (reverse, run) in gear_runs(&pts, &gears) {
            self.reverse_drawn |= reverse;
            self.layers.push(Item::Polyline {
                class: style.class(),
                gear: if reverse { "reverse" } else { "forward" },
                pts: run,
                stroke: Stroke { color: color.clone(), width, opacity, dashed: reverse },
            });
        }
        if style.marks_ends() {
            if let (Some(a), Some(b)) = (pts.first(), pts.last()) {
                let r = (width * 1.2).max(2.5);
                self.layers.push(Item::Dot { class: "traj-start", at: *a, r, color: color.clone() });
                self.layers.push(Item::Dot { class: "traj-end", at: *b, r, color: color.clone() });
            }
        }
        if let Some(label) = label {
            self.add_legend(label, Swatch::Line(Stroke { color, width, opacity: opacity.max(0.6), dashed: false }));
        }
        if self.reverse_drawn {
            self.add_legend(
                "(dashed: reverse gear)",
                Swatch::Line(Stroke { color: "#444444".into(), width: 1.5, opacity: 1.0, dashed: true }),
            );
        }
    }

    /// A timed trajectory; points with negative `v` (reverse gear) are drawn dashed.
    pub fn trajectory(&mut self, traj: &Trajectory, style: TrajStyle, label: Option<&str>) -> &mut Self {
        let pts: Vec<[f64; 2]> = traj.points.iter().map(|p| [p.x, p.y]).collect();
        let gears: Vec<Option<bool>> =
            traj.points.iter().map(|p| if p.v < 0.0 { Some(true) } else if p.v > 0.0 { Some(false) } else { None }).collect();
        self.path(&pts, &gears, &style, label);
        self
    }

    /// A polyline through poses. The gear of each step is inferred from the displacement against
    /// the heading: moving backwards (reverse) is dashed.
    pub fn poses(&mut self, poses: &[Pose], style: TrajStyle, label: Option<&str>) -> &mut Self {
        let pts: Vec<[f64; 2]> = poses.iter().map(|p| [p.x, p.y]).collect();
        let gears: Vec<Option<bool>> = (0..poses.len())
            .map(|i| {
                let (a, b) = if i + 1 < poses.len() { (poses[i], poses[i + 1]) } else { (poses[i.saturating_sub(1)], poses[i]) };
                let along = (b.x - a.x) * a.yaw.cos() + (b.y - a.y) * a.yaw.sin();
                if along < -1e-9 {
                    Some(true)
                } else if along > 1e-9 {
                    Some(false)
                } else {
                    None
                }
            })
            .collect();
        self.path(&pts, &gears, &style, label);
        self
    }

    /// The car's outline at every `every`-th pose (and the last one), in `color`, with a tick from
    /// the footprint's centre to the front bumper to show the heading.
    pub fn footprints(&mut self, poses: &[Pose], every: usize, color: &str) -> &mut Self {
        let every = every.max(1);
        let n = poses.len();
        for (i, pose) in poses.iter().enumerate() {
            if !(i % every == 0 || i + 1 == n) || !pose.is_finite() {
                continue;
            }
            let fp = self.vehicle.footprint(pose);
            self.layers.push(Item::Polygon {
                class: "footprint",
                pts: fp.to_vec(),
                fill: None,
                stroke: Stroke { color: color.into(), width: 1.0, opacity: 0.75, dashed: false },
            });
            let c = self.vehicle.footprint_center(pose);
            let front = [(fp[1][0] + fp[2][0]) / 2.0, (fp[1][1] + fp[2][1]) / 2.0];
            self.layers.push(Item::Polyline {
                class: "footprint-heading",
                gear: "forward",
                pts: vec![[c.x, c.y], front],
                stroke: Stroke { color: color.into(), width: 1.0, opacity: 0.75, dashed: false },
            });
        }
        self
    }

    /// A cross-and-circle marker at (x, y) with a label (e.g. a collision point).
    pub fn marker(&mut self, x: f64, y: f64, color: &str, label: &str) -> &mut Self {
        if !(x.is_finite() && y.is_finite()) {
            return self;
        }
        self.layers.push(Item::Cross { class: "marker", at: [x, y], size: 7.0, color: color.into() });
        if !label.is_empty() {
            self.layers.push(Item::Text {
                class: "marker-label",
                at: [x, y],
                dx: 9.0,
                dy: -7.0,
                anchor: "start",
                text: label.into(),
                color: color.into(),
                size: 11.0,
            });
            self.add_legend(label, Swatch::Cross(color.into()));
        }
        self
    }

    /// A title above the plot.
    pub fn title(&mut self, text: &str) -> &mut Self {
        self.title = Some(text.to_string());
        self
    }

    /// Pixels per metre: the longer side of the view gets about 900 px.
    fn scale(&self) -> f64 {
        let span = (self.view[2] - self.view[0]).max(self.view[3] - self.view[1]);
        (900.0 / span).clamp(4.0, 400.0)
    }

    /// The SVG text.
    pub fn to_svg(&self) -> String {
        let scale = self.scale();
        let [x0, y0, x1, y1] = self.view;
        let (plot_w, plot_h) = ((x1 - x0) * scale, (y1 - y0) * scale);
        let (left, top) = (MARGIN_LEFT, TITLE_BAND);
        // Room for the title (about 0.6 em per character at 16 px).
        let title_w = self.title.as_ref().map_or(0.0, |t| left + 9.5 * t.chars().count() as f64 + 10.0);
        let width = (left + plot_w + MARGIN_RIGHT + LEGEND_WIDTH).max(title_w);
        let legend_h = 24.0 + 20.0 * self.legend.len() as f64;
        let height = (top + plot_h + MARGIN_BOTTOM).max(top + legend_h + 10.0);
        let tx = |x: f64| left + (x - x0) * scale;
        let ty = |y: f64| top + (y1 - y) * scale;
        let pts_attr = |pts: &[[f64; 2]]| {
            let mut s = String::new();
            for p in pts.iter().filter(|p| finite(p)) {
                let _ = write!(s, "{:.2},{:.2} ", tx(p[0]), ty(p[1]));
            }
            s.trim_end().to_string()
        };

        let mut out = String::new();
        let _ = writeln!(out, r##"<?xml version="1.0" encoding="UTF-8"?>"##);
        let _ = writeln!(
            out,
            r##"<svg xmlns="http://www.w3.org/2000/svg" version="1.1" width="{width:.0}" height="{height:.0}" viewBox="0 0 {width:.0} {height:.0}" font-family="DejaVu Sans, Helvetica, Arial, sans-serif">"##
        );
        let _ = writeln!(
            out,
            r##"<defs><clipPath id="plot-area"><rect x="{left:.2}" y="{top:.2}" width="{plot_w:.2}" height="{plot_h:.2}"/></clipPath></defs>"##
        );
        let _ = writeln!(out, r##"<rect class="background" x="0" y="0" width="{width:.0}" height="{height:.0}" fill="white"/>"##);
        if let Some(title) = &self.title {
            let _ = writeln!(
                out,
                r##"<text class="title" x="{:.2}" y="22" font-size="16" font-weight="bold" fill="#222222">{}</text>"##,
                left,
                esc(title)
            );
        }

        // Grid with labels every `step` metres.
        let span = (x1 - x0).max(y1 - y0);
        let step = [0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0]
            .into_iter()
            .find(|s| span / s <= 9.0)
            .unwrap_or(200.0);
        let _ = writeln!(out, r##"<g class="grid" stroke="{GRID_COLOR}" stroke-width="1">"##);
        let mut labels = String::new();
        let mut gx = (x0 / step).ceil() * step;
        while gx <= x1 + 1e-9 {
            let _ = writeln!(out, r##"<line x1="{0:.2}" y1="{1:.2}" x2="{0:.2}" y2="{2:.2}"/>"##, tx(gx), ty(y0), ty(y1));
            let _ = writeln!(
                labels,
                r##"<text x="{:.2}" y="{:.2}" font-size="10" text-anchor="middle" fill="#555555">{}</text>"##,
                tx(gx),
                ty(y0) + 14.0,
                fmt_tick(gx)
            );
            gx += step;
        }
        let mut gy = (y0 / step).ceil() * step;
        while gy <= y1 + 1e-9 {
            let _ = writeln!(out, r##"<line x1="{1:.2}" y1="{0:.2}" x2="{2:.2}" y2="{0:.2}"/>"##, ty(gy), tx(x0), tx(x1));
            let _ = writeln!(
                labels,
                r##"<text x="{:.2}" y="{:.2}" font-size="10" text-anchor="end" fill="#555555">{}</text>"##,
                tx(x0) - 5.0,
                ty(gy) + 3.5,
                fmt_tick(gy)
            );
            gy += step;
        }
        let _ = writeln!(out, "</g>");
        let _ = writeln!(out, r##"<g class="axis-labels">{labels}"##);
        let _ = writeln!(
            out,
            r##"<text x="{:.2}" y="{:.2}" font-size="11" text-anchor="middle" fill="#333333">x [m]</text>"##,
            left + plot_w / 2.0,
            ty(y0) + 30.0
        );
        let _ = writeln!(
            out,
            r##"<text x="14" y="{0:.2}" font-size="11" text-anchor="middle" fill="#333333" transform="rotate(-90 14 {0:.2})">y [m]</text>"##,
            top + plot_h / 2.0
        );
        let _ = writeln!(out, "</g>");

        let _ = writeln!(out, r##"<g class="plot" clip-path="url(#plot-area)">"##);
        for item in self.base.iter().chain(&self.layers).chain(&self.top) {
            render_item(&mut out, item, &tx, &ty, &pts_attr);
        }
        // Scale bar: `step` metres in the lower-right corner of the plot.
        let (bx1, by) = (left + plot_w - 12.0, top + plot_h - 12.0);
        let bx0 = bx1 - step * scale;
        let _ = writeln!(
            out,
            r##"<g class="scale-bar"><rect x="{:.2}" y="{:.2}" width="{:.2}" height="22" fill="white" fill-opacity="0.8"/><line x1="{bx0:.2}" y1="{by:.2}" x2="{bx1:.2}" y2="{by:.2}" stroke="black" stroke-width="3"/><text x="{:.2}" y="{:.2}" font-size="11" text-anchor="middle">{} m</text></g>"##,
            bx0 - 6.0,
            by - 18.0,
            bx1 - bx0 + 12.0,
            (bx0 + bx1) / 2.0,
            by - 6.0,
            fmt_tick(step)
        );
        let _ = writeln!(out, "</g>");
        let _ = writeln!(
            out,
            r##"<rect class="plot-frame" x="{left:.2}" y="{top:.2}" width="{plot_w:.2}" height="{plot_h:.2}" fill="none" stroke="#888888" stroke-width="1"/>"##
        );

        // Legend, right of the plot.
        let lx = left + plot_w + MARGIN_RIGHT;
        let _ = writeln!(out, r##"<g class="legend" font-size="11">"##);
        let _ = writeln!(out, r##"<text x="{lx:.2}" y="{:.2}" font-size="12" font-weight="bold">legend</text>"##, top + 12.0);
        for (i, e) in self.legend.iter().enumerate() {
            let y = top + 30.0 + 20.0 * i as f64;
            match &e.swatch {
                Swatch::Line(s) => {
                    let _ = writeln!(
                        out,
                        r##"<line x1="{lx:.2}" y1="{y:.2}" x2="{:.2}" y2="{y:.2}" {}/>"##,
                        lx + 28.0,
                        stroke_attrs(s)
                    );
                }
                Swatch::Fill { fill, opacity, stroke, dashed } => {
                    let dash = if *dashed { format!(r##" stroke-dasharray="{DASH}""##) } else { String::new() };
                    let _ = writeln!(
                        out,
                        r##"<rect x="{lx:.2}" y="{:.2}" width="28" height="12" fill="{}" fill-opacity="{opacity:.2}" stroke="{}" stroke-width="1"{dash}/>"##,
                        y - 6.0,
                        esc(fill),
                        esc(stroke)
                    );
                }
                Swatch::Cross(color) => {
                    render_cross(&mut out, "legend-marker", lx + 14.0, y, 6.0, color);
                }
            }
            let _ = writeln!(out, r##"<text x="{:.2}" y="{:.2}">{}</text>"##, lx + 36.0, y + 4.0, esc(&e.label));
        }
        let _ = writeln!(out, "</g>");
        let _ = writeln!(out, "</svg>");
        out
    }

    /// Write the SVG to `path`.
    pub fn save_svg(&self, path: &Path) -> std::io::Result<()> {
        std::fs::write(path, self.to_svg())
    }

    /// Save by the file name's extension: `.svg` is written; `.png` is not built in (see the module
    /// documentation) and gives [`PictureError::PngUnsupported`].
    pub fn save(&self, path: &Path) -> Result<(), PictureError> {
        let p = path.display().to_string();
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        match ext.as_str() {
            "svg" => self.save_svg(path).map_err(|source| PictureError::Io { path: p, source }),
            "png" => Err(PictureError::PngUnsupported { path: p }),
            _ => Err(PictureError::UnknownFormat { path: p, ext }),
        }
    }
}

/// A grid tick: "1", "-0.5".
fn fmt_tick(v: f64) -> String {
    let v = if v.abs() < 1e-9 { 0.0 } else { v };
    if (v - v.round()).abs() < 1e-9 {
        format!("{v:.0}")
    } else {
        format!("{v:.1}")
    }
}

fn stroke_attrs(s: &Stroke) -> String {
    let dash = if s.dashed { format!(r##" stroke-dasharray="{DASH}""##) } else { String::new() };
    format!(
        r##"stroke="{}" stroke-width="{:.2}" stroke-opacity="{:.2}" stroke-linejoin="round" stroke-linecap="round"{dash}"##,
        esc(&s.color),
        s.width,
        s.opacity
    )
}

fn render_cross(out: &mut String, class: &str, x: f64, y: f64, size: f64, color: &str) {
    let c = esc(color);
    let _ = writeln!(
        out,
        r##"<g class="{class}" stroke="{c}" stroke-width="2"><circle cx="{x:.2}" cy="{y:.2}" r="{size:.2}" fill="none"/><line x1="{:.2}" y1="{:.2}" x2="{:.2}" y2="{:.2}"/><line x1="{:.2}" y1="{:.2}" x2="{:.2}" y2="{:.2}"/></g>"##,
        x - size,
        y - size,
        x + size,
        y + size,
        x - size,
        y + size,
        x + size,
        y - size
    );
}

fn render_item(
    out: &mut String,
    item: &Item,
    tx: &dyn Fn(f64) -> f64,
    ty: &dyn Fn(f64) -> f64,
    pts_attr: &dyn Fn(&[[f64; 2]]) -> String,
) {
    match item {
        Item::Polygon { class, pts, fill, stroke } => {
            if pts.iter().filter(|p| finite(p)).count() < 2 {
                return;
            }
            let fill = match fill {
                Some((c, o)) => format!(r##"fill="{}" fill-opacity="{:.2}""##, esc(c), o),
                None => r##"fill="none""##.to_string(),
            };
            let _ = writeln!(out, r##"<polygon class="{class}" points="{}" {fill} {}/>"##, pts_attr(pts), stroke_attrs(stroke));
        }
        Item::Polyline { class, gear, pts, stroke } => {
            if pts.iter().filter(|p| finite(p)).count() < 2 {
                return;
            }
            let _ = writeln!(
                out,
                r##"<polyline class="{class}" data-gear="{gear}" points="{}" fill="none" {}/>"##,
                pts_attr(pts),
                stroke_attrs(stroke)
            );
        }
        Item::Dot { class, at, r, color } => {
            let _ = writeln!(
                out,
                r##"<circle class="{class}" cx="{:.2}" cy="{:.2}" r="{r:.2}" fill="{}"/>"##,
                tx(at[0]),
                ty(at[1]),
                esc(color)
            );
        }
        Item::Cross { class, at, size, color } => render_cross(out, class, tx(at[0]), ty(at[1]), *size, color),
        Item::Text { class, at, dx, dy, text, color, size, anchor } => {
            let _ = writeln!(
                out,
                r##"<text class="{class}" x="{:.2}" y="{:.2}" font-size="{size:.1}" text-anchor="{anchor}" fill="{}">{}</text>"##,
                tx(at[0]) + dx,
                ty(at[1]) + dy,
                esc(color),
                esc(text)
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trajectory::TrajPoint;

    /// The lab map with one moving box, built from inline TOML so the test does not depend on the
    /// scene files.
    fn lab_scene() -> Scene {
        let toml = r#"
            name = "test"
            vehicle = "f1tenth"
            [map]
            format = "tpcap"
            file = "../maps/map414diffuser.csv"
            [goal]
            x = 2.791950225830078
            y = 3.3725085258483887
            yaw = -0.08930157590531652
            [start]
            x = 0.86
            y = 0.03
            yaw = 0.0
            [[obstacles]]
            length = 0.6
            width = 0.4
            x = 3.5
            y = 1.2
            yaw = 3.141592653589793
            speed = 0.4
            t_end = 7.1
        "#;
        let path = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../scenes/picture_test.toml"));
        Scene::from_toml(toml, path).unwrap()
    }

    fn parse(svg: &str) -> roxmltree::Document<'_> {
        roxmltree::Document::parse(svg).unwrap_or_else(|e| panic!("SVG is not well-formed XML: {e}\n{svg}"))
    }

    fn with_class<'a, 'i>(doc: &'a roxmltree::Document<'i>, tag: &str, class: &str) -> Vec<roxmltree::Node<'a, 'i>> {
        doc.descendants()
            .filter(|n| n.has_tag_name(tag) && n.attribute("class").is_some_and(|c| c.split(' ').any(|c| c == class)))
            .collect()
    }

    fn num(n: &roxmltree::Node, attr: &str) -> f64 {
        n.attribute(attr).unwrap_or_else(|| panic!("no {attr}")).parse().unwrap()
    }

    fn straight(v: &[f64]) -> Trajectory {
        let mut x = 0.5;
        let points = v
            .iter()
            .enumerate()
            .map(|(i, &v)| {
                let p = TrajPoint { t: i as f64 * 0.1, x, y: 0.5, yaw: 0.0, v };
                x += v * 0.1;
                p
            })
            .collect();
        Trajectory::new(points)
    }

    #[test]
    fn svg_is_well_formed_with_one_polygon_per_obstacle() {
        let scene = lab_scene();
        let mut pic = Picture::new(&scene);
        pic.title("SS <test> & \"quotes\"");
        let svg = pic.to_svg();
        let doc = parse(&svg);
        assert!(doc.root_element().has_tag_name("svg"));
        assert_eq!(with_class(&doc, "polygon", "obstacle").len(), 13);
        assert_eq!(with_class(&doc, "polygon", "moving-obstacle").len(), 1);
        assert_eq!(with_class(&doc, "polygon", "goal").len(), 2, "outline and arrow head");
        assert_eq!(with_class(&doc, "polygon", "start").len(), 2);
        let title = with_class(&doc, "text", "title");
        assert_eq!(title[0].text(), Some("SS <test> & \"quotes\""));
        let legend: Vec<&str> = with_class(&doc, "g", "legend")[0].descendants().filter_map(|n| n.text()).collect();
        for want in ["static obstacle", "goal", "start", "moving obstacle (t=0)", "planning bounds"] {
            assert!(legend.contains(&want), "{legend:?}");
        }
    }

    #[test]
    fn world_y_points_up() {
        let scene = lab_scene();
        let mut pic = Picture::new(&scene);
        pic.marker(1.0, 1.0, "red", "low").marker(1.0, 2.0, "blue", "high").marker(2.0, 1.0, "green", "right");
        let svg = pic.to_svg();
        let doc = parse(&svg);
        let circles: Vec<(f64, f64)> = with_class(&doc, "g", "marker")
            .iter()
            .map(|g| {
                let c = g.children().find(|n| n.has_tag_name("circle")).unwrap();
                (num(&c, "cx"), num(&c, "cy"))
            })
            .collect();
        assert_eq!(circles.len(), 3);
        let s = pic.scale();
        // One metre up is `scale` pixels towards the top (smaller SVG y); one metre right is +scale.
        assert!((circles[0].1 - circles[1].1 - s).abs() < 0.02, "{circles:?}");
        assert!((circles[2].0 - circles[0].0 - s).abs() < 0.02, "{circles:?}");
        assert!(svg.contains(">low</text>"));
    }

    #[test]
    fn chosen_is_bolder_than_candidates_and_executed_differs() {
        let scene = lab_scene();
        let mut pic = Picture::new(&scene);
        let t = straight(&[1.0; 10]);
        pic.trajectory(&t, TrajStyle::Candidate, Some("candidates"))
            .trajectory(&t, TrajStyle::Candidate, Some("candidates"))
            .trajectory(&t, TrajStyle::Chosen, Some("chosen"))
            .trajectory(&t, TrajStyle::Executed, Some("executed"));
        let svg = pic.to_svg();
        let doc = parse(&svg);
        let cand = with_class(&doc, "polyline", "traj-candidate");
        let chosen = with_class(&doc, "polyline", "traj-chosen");
        let exec = with_class(&doc, "polyline", "traj-executed");
        assert_eq!((cand.len(), chosen.len(), exec.len()), (2, 1, 1));
        let w = |n: &roxmltree::Node| num(n, "stroke-width");
        assert!(w(&chosen[0]) > w(&cand[0]) * 2.0);
        assert!(num(&cand[0], "stroke-opacity") < num(&chosen[0], "stroke-opacity"));
        assert_ne!(exec[0].attribute("stroke"), chosen[0].attribute("stroke"));
        assert_ne!(cand[0].attribute("stroke"), chosen[0].attribute("stroke"));
        // The legend lists "candidates" once.
        assert_eq!(svg.matches(">candidates</text>").count(), 1);
        // All 10 points are drawn.
        assert_eq!(chosen[0].attribute("points").unwrap().split(' ').count(), 10);
    }

    #[test]
    fn ghosts_for_each_time_fade_out() {
        let scene = lab_scene();
        let mut pic = Picture::new(&scene);
        pic.obstacle_ghosts(&[1.0, 2.0, 3.5]);
        let svg = pic.to_svg();
        let doc = parse(&svg);
        let ghosts = with_class(&doc, "polygon", "ghost");
        assert_eq!(ghosts.len(), 3);
        let op: Vec<f64> = ghosts.iter().map(|g| num(g, "stroke-opacity")).collect();
        assert!(op[0] > op[1] && op[1] > op[2], "{op:?}");
        let labels: Vec<&str> = with_class(&doc, "text", "ghost-label").iter().filter_map(|n| n.text()).collect();
        assert_eq!(labels, ["t=1.0s", "t=2.0s", "t=3.5s"]);
        // The box drives west at 0.4 m/s: the ghost at 2 s is 0.4 m left of the one at 1 s.
        let first_x = |g: &roxmltree::Node| -> f64 {
            g.attribute("points").unwrap().split(' ').next().unwrap().split(',').next().unwrap().parse().unwrap()
        };
        assert!((first_x(&ghosts[0]) - first_x(&ghosts[1]) - 0.4 * pic.scale()).abs() < 0.05);
    }

    #[test]
    fn reverse_segments_are_dashed() {
        let scene = lab_scene();
        let mut pic = Picture::new(&scene);
        let t = straight(&[1.0, 1.0, 1.0, 0.0, -1.0, -1.0, -1.0, 0.0]);
        pic.trajectory(&t, TrajStyle::Chosen, None);
        let svg = pic.to_svg();
        let doc = parse(&svg);
        let lines = with_class(&doc, "polyline", "traj-chosen");
        assert_eq!(lines.len(), 2, "{svg}");
        assert_eq!(lines[0].attribute("data-gear"), Some("forward"));
        assert_eq!(lines[0].attribute("stroke-dasharray"), None);
        assert_eq!(lines[1].attribute("data-gear"), Some("reverse"));
        assert!(lines[1].attribute("stroke-dasharray").is_some());
        // The runs share the junction point (no gap in the line).
        let last_fwd = lines[0].attribute("points").unwrap().split(' ').next_back().unwrap();
        let first_rev = lines[1].attribute("points").unwrap().split(' ').next().unwrap();
        assert_eq!(last_fwd, first_rev);
        assert!(svg.contains("dashed: reverse gear"));
        // An all-forward trajectory has no dashes.
        let mut pic = Picture::new(&scene);
        pic.trajectory(&straight(&[1.0; 5]), TrajStyle::Chosen, None);
        let svg = pic.to_svg();
        let doc = parse(&svg);
        assert!(with_class(&doc, "polyline", "traj-chosen").iter().all(|n| n.attribute("stroke-dasharray").is_none()));
    }

    #[test]
    fn poses_infer_reverse_and_footprints_are_sampled() {
        let scene = lab_scene();
        let mut pic = Picture::new(&scene);
        // Facing +x, moving +x, then facing +x moving -x (backing up).
        let poses: Vec<Pose> = [0.5, 0.6, 0.7, 0.6, 0.5].iter().map(|&x| Pose::new(x, 0.5, 0.0)).collect();
        pic.poses(&poses, TrajStyle::Executed, Some("executed")).footprints(&poses, 2, "#d62728");
        let svg = pic.to_svg();
        let doc = parse(&svg);
        let lines = with_class(&doc, "polyline", "traj-executed");
        let gears: Vec<_> = lines.iter().map(|n| n.attribute("data-gear").unwrap()).collect();
        assert_eq!(gears, ["forward", "reverse"]);
        // Poses 0, 2 and 4 (the last).
        assert_eq!(with_class(&doc, "polygon", "footprint").len(), 3);
        let mut pic = Picture::new(&scene);
        pic.footprints(&poses[..4], 2, "black");
        let doc_svg = pic.to_svg();
        let doc = parse(&doc_svg);
        assert_eq!(with_class(&doc, "polygon", "footprint").len(), 3, "0, 2 and the last (3)");
    }

    #[test]
    fn save_by_extension() {
        let scene = lab_scene();
        let pic = Picture::new(&scene);
        let dir = tempfile::tempdir().unwrap();
        let svg = dir.path().join("a.svg");
        pic.save(&svg).unwrap();
        let text = std::fs::read_to_string(&svg).unwrap();
        parse(&text);
        assert_eq!(text, pic.to_svg());
        let e = pic.save(&dir.path().join("a.png")).unwrap_err();
        assert!(matches!(e, PictureError::PngUnsupported { .. }));
        assert!(e.to_string().contains("rsvg-convert"), "{e}");
        assert!(!dir.path().join("a.png").exists());
        assert!(matches!(pic.save(&dir.path().join("a.jpg")), Err(PictureError::UnknownFormat { .. })));
        assert!(matches!(pic.save(&dir.path().join("no/such/dir/a.svg")), Err(PictureError::Io { .. })));
    }

    #[test]
    fn non_finite_points_are_skipped() {
        let scene = lab_scene();
        let mut pic = Picture::new(&scene);
        let mut t = straight(&[1.0; 4]);
        t.points[1].x = f64::NAN;
        pic.trajectory(&t, TrajStyle::Custom { color: "teal".into(), width: 2.0, opacity: 0.5 }, Some("custom"));
        pic.marker(f64::INFINITY, 0.0, "red", "never");
        let svg = pic.to_svg();
        assert!(!svg.contains("NaN") && !svg.contains("inf"));
        let doc = parse(&svg);
        let l = with_class(&doc, "polyline", "traj-custom");
        assert_eq!(l[0].attribute("points").unwrap().split(' ').count(), 3);
        assert_eq!(l[0].attribute("stroke"), Some("teal"));
        assert!(!svg.contains("never"));
    }

    /// Writes /tmp/scene_ss.svg, /tmp/scene_cs1.svg and /tmp/scene_example_ros.svg for a person to
    /// look at: `cargo test -p rstp-proto picture::tests::render_scenes -- --ignored`.
    #[test]
    #[ignore]
    fn render_scenes() {
        let scenes = concat!(env!("CARGO_MANIFEST_DIR"), "/../scenes");
        for (file, out) in [("ss.toml", "scene_ss"), ("cs1.toml", "scene_cs1"), ("example_ros.toml", "scene_example_ros")] {
            let path = Path::new(scenes).join(file);
            let scene = match Scene::load(&path) {
                Ok(s) => s,
                Err(e) if file == "ss.toml" => {
                    eprintln!("{e}; using the lab map directly");
                    lab_scene()
                }
                Err(e) => panic!("{e}"),
            };
            let mut pic = Picture::new(&scene);
            pic.title(&format!("{} — {}", scene.name, scene.description)).obstacle_ghosts(&[1.0, 2.0, 3.0, 4.0]);
            if let Some(s) = scene.start {
                // A made-up path from the start: forward, then a short reverse, for the styles.
                let mut pts = Vec::new();
                let (mut x, mut y, mut yaw) = (s.x, s.y, s.yaw);
                for i in 0..40 {
                    let v = if i < 30 { 0.8 } else { -0.5 };
                    pts.push(TrajPoint { t: i as f64 * 0.1, x, y, yaw, v });
                    x += v * 0.1 * yaw.cos();
                    y += v * 0.1 * yaw.sin();
                    yaw += if i < 30 { 0.02 } else { 0.0 };
                }
                let t = Trajectory::new(pts);
                for k in 0..5 {
                    let mut c = t.clone();
                    c.points.iter_mut().enumerate().for_each(|(i, p)| p.y += (k as f64 - 2.0) * 0.004 * i as f64);
                    pic.trajectory(&c, TrajStyle::Candidate, Some("candidates"));
                }
                pic.trajectory(&t, TrajStyle::Chosen, Some("chosen"));
                pic.footprints(&t.poses(), 10, "#0b3dbd");
                pic.marker(x, y, "#d62728", "example marker");
            }
            let dest = Path::new("/tmp").join(format!("{out}.svg"));
            pic.save(&dest).unwrap();
            eprintln!("wrote {}", dest.display());
        }
    }
}
