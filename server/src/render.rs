//! `rstp-server render FILE.mcap --at T [--svg F] [--png F]`: one moment of a recording
//! ([`crate::record`], docs/foxglove.md) drawn with the run pictures ([`rstp_proto::picture`]): the
//! map, bounds and goal as recorded; the moving boxes where they were then and their predicted
//! paths; the newest request's candidates coloured by the filter's verdict; its chosen plan; the
//! car's footprint and the path it drove up to then. The PNG is the SVG rasterised (resvg).
//!
//! The recording is read with the `mcap` crate and its messages decoded with the schemas' own
//! protobuf types (the Foxglove SDK's), not with anything of the writer's.

use foxglove::schemas::{FrameTransform, Quaternion, SceneEntity, SceneUpdate};
use prost::Message as _;
use rstp_proto::map::StaticMap;
use rstp_proto::picture::{Picture, TrajStyle};
use rstp_proto::record::{topics, Verdict};
use rstp_proto::scene::Bounds;
use rstp_proto::{MovingBox, Pose, Scene, Vehicle};
use std::path::{Path, PathBuf};

/// Arguments of `rstp-server render`.
#[derive(Debug, Clone, clap::Args)]
pub struct RenderArgs {
    /// The recording (`--record` of demo, serve, plan or rstp-onboard run).
    pub file: PathBuf,
    /// The moment to draw: seconds after the recording's first message (default: its end).
    #[arg(long)]
    pub at: Option<f64>,
    /// Write the picture as SVG here.
    #[arg(long)]
    pub svg: Option<PathBuf>,
    /// Write the picture as PNG here.
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Pixels per SVG pixel in the PNG.
    #[arg(long, default_value_t = 2.0)]
    pub scale: f32,
}

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: not a readable MCAP file: {msg}")]
    Mcap { path: String, msg: String },
    #[error("{path}: {msg}")]
    Content { path: String, msg: String },
    #[error("PNG {path}: {msg}")]
    Png { path: String, msg: String },
    #[error("give --svg FILE and/or --png FILE")]
    NoOutput,
}

/// What the recording shows at one moment (the newest message of each topic up to it).
#[derive(Debug, Default)]
pub struct Moment {
    /// Seconds after the first message.
    pub at: f64,
    pub duration_s: f64,
    pub map: Option<SceneUpdate>,
    pub goal: Option<SceneUpdate>,
    /// The newest request's candidate entities, every batch.
    pub candidates: Vec<SceneEntity>,
    pub plan: Option<SceneUpdate>,
    pub boxes: Option<SceneUpdate>,
    pub obstacles: Option<SceneUpdate>,
    /// The car's poses up to the moment (of the frame of the newest pose: in an `eval --record`
    /// recording, the start's run, not the runs before it).
    pub car: Vec<Pose>,
    /// The newest plan event.
    pub event: Option<serde_json::Value>,
}

fn yaw_of(q: &Option<Quaternion>) -> f64 {
    q.as_ref().map_or(0.0, |q| 2.0 * q.z.atan2(q.w))
}

fn pose_of(p: &Option<foxglove::schemas::Pose>) -> Pose {
    match p {
        Some(p) => {
            let v = p.position.unwrap_or_default();
            Pose::new(v.x, v.y, yaw_of(&p.orientation))
        }
        None => Pose::new(0.0, 0.0, 0.0),
    }
}

/// Reads the moment `at` (s after the first message; None: the end) of the recording in `bytes`.
pub fn moment(bytes: &[u8], at: Option<f64>) -> Result<Moment, String> {
    let mut first: Option<u64> = None;
    let mut last = 0u64;
    for m in mcap::MessageStream::new(bytes).map_err(|e| e.to_string())? {
        let m = m.map_err(|e| e.to_string())?;
        first = Some(first.map_or(m.log_time, |f| f.min(m.log_time)));
        last = last.max(m.log_time);
    }
    let first = first.ok_or("the recording holds no messages")?;
    let duration_s = (last - first) as f64 / 1e9;
    let at = at.unwrap_or(duration_s);
    let until = first.saturating_add((at.max(0.0) * 1e9) as u64);
    let mut out = Moment { at, duration_s, ..Moment::default() };
    let scene = |data: &[u8]| SceneUpdate::decode(data).map_err(|e| e.to_string());
    let mut messages: Vec<_> = mcap::MessageStream::new(bytes).map_err(|e| e.to_string())?.collect::<Result<_, _>>().map_err(|e| e.to_string())?;
    messages.sort_by_key(|m| m.log_time);
    let mut car_frame = String::new();
    for m in messages.iter().filter(|m| m.log_time <= until) {
        let data = &m.data[..];
        match m.channel.topic.as_str() {
            topics::MAP => out.map = Some(scene(data)?),
            topics::GOAL => out.goal = Some(scene(data)?),
            topics::PLAN => out.plan = Some(scene(data)?),
            topics::CAR_PLAN if out.plan.is_none() => out.plan = Some(scene(data)?),
            topics::BOXES => out.boxes = Some(scene(data)?),
            topics::OBSTACLES => out.obstacles = Some(scene(data)?),
            topics::CANDIDATES => {
                let u = scene(data)?;
                if !u.deletions.is_empty() {
                    out.candidates.clear();
                }
                out.candidates.extend(u.entities);
            }
            topics::TF => {
                let t = FrameTransform::decode(data).map_err(|e| e.to_string())?;
                let v = t.translation.unwrap_or_default();
                if t.child_frame_id != car_frame {
                    out.car.clear();
                    car_frame = t.child_frame_id;
                }
                out.car.push(Pose::new(v.x, v.y, yaw_of(&t.rotation)));
            }
            topics::EVENTS => out.event = serde_json::from_slice(data).ok(),
            _ => {}
        }
    }
    Ok(out)
}

/// The points of an entity's lines as poses heading along the line.
fn line_poses(points: &[foxglove::schemas::Point3]) -> Vec<Pose> {
    let n = points.len();
    (0..n)
        .map(|i| {
            let (a, b) = if i + 1 < n { (&points[i], &points[i + 1]) } else { (&points[i.saturating_sub(1)], &points[i]) };
            Pose::new(points[i].x, points[i].y, (b.y - a.y).atan2(b.x - a.x))
        })
        .collect()
}

fn meta<'a>(e: &'a SceneEntity, key: &str) -> Option<&'a str> {
    e.metadata.iter().find(|kv| kv.key == key).map(|kv| kv.value.as_str())
}

fn hex(c: [f64; 4]) -> String {
    let b = |v: f64| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    format!("#{:02x}{:02x}{:02x}", b(c[0]), b(c[1]), b(c[2]))
}

/// The picture of a moment.
pub fn picture(m: &Moment, title: &str) -> Result<Picture, String> {
    let map = m.map.as_ref().ok_or("the recording holds no map (/map) by then")?;
    let entity = |id: &str| map.entities.iter().find(|e| e.id == id);
    let polygons = entity("map").map_or(vec![], |e| e.lines.iter().map(|l| l.points.iter().map(|p| [p.x, p.y]).collect()).collect());
    let frame: Vec<[f64; 2]> = entity("bounds").and_then(|e| e.lines.first()).map_or(vec![], |l| l.points.iter().map(|p| [p.x, p.y]).collect());
    let (xs, ys): (Vec<f64>, Vec<f64>) = frame.iter().map(|p| (p[0], p[1])).unzip();
    let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    let max = |v: &[f64]| v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let bounds = Bounds { x_min: min(&xs), y_min: min(&ys), x_max: max(&xs), y_max: max(&ys) };
    let goal = m
        .goal
        .as_ref()
        .and_then(|g| g.entities.first())
        .and_then(|e| e.arrows.first())
        .map_or(Pose::new(0.0, 0.0, 0.0), |a| pose_of(&a.pose));
    // The boxes where they are at the moment: standing boxes of the picture's scene.
    let boxes = m.boxes.as_ref().or(m.obstacles.as_ref());
    let obstacles: Vec<MovingBox> = boxes
        .map(|u| {
            u.entities
                .iter()
                .flat_map(|e| &e.cubes)
                .map(|c| {
                    let p = pose_of(&c.pose);
                    let s = c.size.unwrap_or_default();
                    MovingBox { length: s.x, width: s.y, x: p.x, y: p.y, yaw: p.yaw, speed: 0.0, t_start: 0.0, t_end: 0.0 }
                })
                .collect()
        })
        .unwrap_or_default();
    let scene = Scene {
        name: entity("map").and_then(|e| meta(e, "scene")).unwrap_or("recording").to_string(),
        description: String::new(),
        vehicle: Vehicle::f1tenth(),
        map: StaticMap { polygons },
        goal,
        start: None,
        bounds,
        obstacles,
        path: PathBuf::new(),
        map_path: PathBuf::new(),
        map_sha256: String::new(),
    };
    let mut pic = Picture::new(&scene);
    pic.title(title);
    let mut labelled = Vec::new();
    for e in &m.candidates {
        let verdict = meta(e, "verdict").and_then(Verdict::from_name).unwrap_or(Verdict::Invalid);
        let label = (!labelled.contains(&verdict)).then(|| {
            labelled.push(verdict);
            verdict.name()
        });
        let width = if verdict == Verdict::Chosen { 2.0 } else { 1.0 };
        let style = TrajStyle::Custom { color: hex(verdict.color()), width, opacity: verdict.color()[3].max(0.5) };
        for l in &e.lines {
            pic.poses(&line_poses(&l.points), style.clone(), label);
        }
    }
    if let Some(b) = boxes {
        let mut first = true;
        for l in b.entities.iter().flat_map(|e| &e.lines) {
            let style = TrajStyle::Custom { color: "#c51b7d".into(), width: 1.2, opacity: 0.6 };
            pic.poses(&line_poses(&l.points), style, first.then_some("box path"));
            first = false;
        }
    }
    if let Some(l) = m.plan.as_ref().and_then(|p| p.entities.first()).and_then(|e| e.lines.first()) {
        pic.poses(&line_poses(&l.points), TrajStyle::Chosen, Some("plan"));
    }
    if let Some(car) = m.car.last() {
        pic.poses(&m.car, TrajStyle::Executed, Some("driven"));
        pic.footprints(&[*car], 1, "#1f77b4");
    }
    Ok(pic)
}

/// Rasterises an SVG to a PNG at `scale` (white background).
pub fn save_png(svg: &str, path: &Path, scale: f32) -> Result<(), RenderError> {
    let p = path.display().to_string();
    let err = |msg: String| RenderError::Png { path: p.clone(), msg };
    let mut opt = resvg::usvg::Options::default();
    opt.fontdb_mut().load_system_fonts();
    let tree = resvg::usvg::Tree::from_str(svg, &opt).map_err(|e| err(e.to_string()))?;
    let size = tree.size();
    let (w, h) = ((size.width() * scale).ceil() as u32, (size.height() * scale).ceil() as u32);
    let mut pixmap = resvg::tiny_skia::Pixmap::new(w, h).ok_or_else(|| err(format!("cannot make a {w}x{h} image")))?;
    pixmap.fill(resvg::tiny_skia::Color::WHITE);
    resvg::render(&tree, resvg::tiny_skia::Transform::from_scale(scale, scale), &mut pixmap.as_mut());
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| RenderError::Io { path: dir.display().to_string(), source })?;
    }
    // Opaque pixels: premultiplied RGBA is plain RGBA.
    image::save_buffer(path, pixmap.data(), w, h, image::ExtendedColorType::Rgba8).map_err(|e| err(e.to_string()))
}

/// `rstp-server render`: returns what was written.
pub fn render_command(args: &RenderArgs) -> Result<String, RenderError> {
    if args.svg.is_none() && args.png.is_none() {
        return Err(RenderError::NoOutput);
    }
    let path = args.file.display().to_string();
    let bytes = std::fs::read(&args.file).map_err(|source| RenderError::Io { path: path.clone(), source })?;
    let m = moment(&bytes, args.at).map_err(|msg| RenderError::Mcap { path: path.clone(), msg })?;
    let what = match &m.event {
        Some(e) => format!(
            "request {} {}{}",
            e.get("request_id").map_or(String::new(), |v| v.to_string()),
            if e.get("confirms").is_some_and(|c| !c.is_null()) { "confirmed" } else { e.get("status").and_then(|v| v.as_str()).unwrap_or("") },
            e.get("planning_ms").and_then(|v| v.as_f64()).map_or(String::new(), |ms| format!(" ({ms:.0} ms)"))
        ),
        None => "no request yet".into(),
    };
    let name = args.file.file_name().map_or(path.clone(), |n| n.to_string_lossy().into_owned());
    let pic = picture(&m, &format!("{name} at t = {:.1} s of {:.1} s: {what}", m.at, m.duration_s))
        .map_err(|msg| RenderError::Content { path: path.clone(), msg })?;
    let svg = pic.to_svg();
    let mut wrote = vec![];
    if let Some(p) = &args.svg {
        if let Some(dir) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| RenderError::Io { path: dir.display().to_string(), source })?;
        }
        std::fs::write(p, &svg).map_err(|source| RenderError::Io { path: p.display().to_string(), source })?;
        wrote.push(p.display().to_string());
    }
    if let Some(p) = &args.png {
        save_png(&svg, p, args.scale)?;
        wrote.push(p.display().to_string());
    }
    Ok(format!("t = {:.2} s of {:.2} s ({} candidates, {what}): wrote {}", m.at, m.duration_s, m.candidates.len(), wrote.join(", ")))
}
