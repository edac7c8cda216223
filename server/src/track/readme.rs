//! The track's `README.md`: what was made, on which machine, how long each step took, the quality
//! gate, F.Rate and C.T, the pictures, and the commands that use the track.

use super::build::{summary_file, TrackSettings};
use super::layout::Track;
use super::profile::Profile;
use super::stamp::{utc_date, Stamps};
use super::TrackError;
use std::fmt::Write as _;

const STEPS: [(&str, &str); 14] = [
    ("scene", "the map copied, scene.toml, scene.svg"),
    ("starts", "the start set D_A"),
    ("boxes", "random box layouts with their start sets"),
    ("demos-static", "static MPC demonstrations"),
    ("demos-dynamic", "demonstrations with a random moving box"),
    ("train-stm", "StM training (side by side with DyM)"),
    ("train-dym", "DyM training (side by side with StM)"),
    ("export-stm", "StM's ONNX bundle"),
    ("export-dym", "DyM's ONNX bundle"),
    ("gate-static", "quality gate, StM on D_A"),
    ("gate-boxes", "quality gate, StM + DyM on a box layout"),
    ("plan", "one plan from the scene's start"),
    ("eval-static", "eval on D_A"),
    ("eval-boxes", "eval on the box layouts"),
];

fn read_json(path: &std::path::Path) -> Option<serde_json::Value> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

fn pct(v: Option<f64>) -> String {
    v.map(|v| format!("{:.1} %", 100.0 * v)).unwrap_or_else(|| "–".into())
}

fn secs(v: Option<f64>) -> String {
    v.map(|v| format!("{v:.3} s")).unwrap_or_else(|| "–".into())
}

fn duration(s: f64) -> String {
    if s >= 60.0 {
        format!("{} min {:02.0} s", (s / 60.0).floor(), s % 60.0)
    } else {
        format!("{s:.1} s")
    }
}

/// Writes `README.md` from the track's stamps and summaries.
pub fn write(track: &Track, profile: &Profile, settings: &TrackSettings) -> Result<(), TrackError> {
    let text = render(track, profile, settings);
    let p = track.readme();
    std::fs::write(&p, text).map_err(|e| TrackError::io(&p, e))
}

/// The README's text.
pub fn render(track: &Track, profile: &Profile, settings: &TrackSettings) -> String {
    let stamps = Stamps::new(&track.root);
    let name = &settings.name;
    let mut s = String::new();
    let finished = STEPS.iter().filter_map(|(k, _)| stamps.read(k)).map(|st| st.finished_unix_s).max().unwrap_or(0);
    let _ = writeln!(s, "# Track {name}\n");
    let _ = writeln!(
        s,
        "Made by `rstp-server track new` (profile **{}**, device {}, seed {}) from the map `{}`, last step finished {} (UTC). \
         [docs/tracks.md](../../docs/tracks.md) explains the steps and the profiles.\n",
        profile.label(),
        settings.device,
        settings.seed,
        settings.map_source,
        utc_date(finished)
    );
    let _ = writeln!(s, "```sh\n{}\n```\n", settings.command);
    let g = settings.goal;
    let st = settings.start;
    let _ = writeln!(s, "Goal ({:.3}, {:.3}, {:.3}), the demo's start ({:.3}, {:.3}, {:.3}).\n", g.x, g.y, g.yaw, st.x, st.y, st.yaw);
    let m = &settings.machine;
    let load = m.load_at_start.map(|l| format!(", load average {l:.2} when it started (other jobs beside it)")).unwrap_or_default();
    let gpu = m.gpu.clone().unwrap_or_else(|| "no GPU".into());
    let _ = writeln!(s, "**Machine.** {}, {} cores ({}), {gpu}{load}; Python {}, torch {}.\n", m.cpu, m.cores, std::env::consts::ARCH, settings.python.python, settings.python.torch);
    if profile.label() == "quick" {
        let _ = writeln!(s, "The quick profile checks that every step works; its tiny models are not meant to plan well.\n");
    }

    // Results.
    let _ = writeln!(s, "## Results\n");
    let _ = writeln!(s, "| start set | planner | starts | F.Rate | C.Rate | C.T mean | C.T max |");
    let _ = writeln!(s, "|---|---|---|---|---|---|---|");
    for (label, what) in [("static", "D_A (no boxes)"), ("boxes", "the box layouts' fair starts")] {
        if let Some(v) = read_json(&summary_file(track, label)) {
            let f = |k: &str| v.get(k).and_then(serde_json::Value::as_f64);
            let ct = |k: &str| v.get("ct_s").and_then(|c| c.get(k)).and_then(serde_json::Value::as_f64);
            let n = v.get("n").and_then(serde_json::Value::as_u64).unwrap_or(0);
            let tracker = v.get("tracker").and_then(serde_json::Value::as_str).unwrap_or("");
            let _ = writeln!(s, "| {what} | rstp, tracker {tracker} | {n} | {} | {} | {} | {} |", pct(f("f_rate")), pct(f("c_rate")), secs(ct("mean")), secs(ct("max")));
        }
    }
    let _ = writeln!(s, "\nC.T is the wall time of one planning request on this machine, failures included (`eval`, [docs/evaluation.md](../../docs/evaluation.md)); per-start records in `eval/*.csv`.\n");
    let _ = writeln!(s, "Quality gate (raw samples of the reference sampler, no safety filter; `quality/*.json`):\n");
    let _ = writeln!(s, "| gate | models | starts x samples | collision-free | pass | starts with a passing sample |");
    let _ = writeln!(s, "|---|---|---|---|---|---|");
    for (label, models) in [("static", "StM"), ("boxes", "StM + DyM (nu 0.3)")] {
        if let Some(v) = read_json(&track.quality().join(format!("{label}.json"))) {
            let f = |k: &str| v.get(k).and_then(serde_json::Value::as_f64);
            let u = |k: &str| v.get(k).and_then(serde_json::Value::as_u64).unwrap_or(0);
            let per = u("samples") / u("starts").max(1);
            let _ = writeln!(s, "| {label} | {models} | {} x {per} | {} | {} | {} |", u("starts"), pct(f("collision_free")), pct(f("pass")), pct(f("starts_with_a_pass")));
        }
    }

    // Steps and times.
    let _ = writeln!(s, "\n## Steps and wall times\n");
    let _ = writeln!(s, "| step | what | wall time | detail |");
    let _ = writeln!(s, "|---|---|---|---|");
    let mut total = 0.0;
    for (step, what) in STEPS.iter() {
        let Some(stamp) = stamps.read(step) else {
            let _ = writeln!(s, "| {step} | {what} | not run yet | |");
            continue;
        };
        total += if *step == "train-dym" && stamps.read("train-stm").is_some() { 0.0 } else { stamp.wall_s };
        let detail = detail(track, profile, step);
        let _ = writeln!(s, "| {step} | {what} | {} | {detail} |", duration(stamp.wall_s));
    }
    let _ = writeln!(
        s,
        "\nIn all about {} (the two trainings ran side by side: their times overlap; the last run of each step counts, a resumed \
         training only its last part).\n",
        duration(total)
    );

    // Pictures.
    let _ = writeln!(s, "## Pictures\n");
    for (file, what) in [
        ("scene.svg", "the map, the start and the goal"),
        ("starts/d_a.svg", "the start set D_A"),
        ("data/static/sample.svg", "static demonstrations"),
        ("data/dynamic/sample.svg", "demonstrations with a moving box"),
        ("training/stm_loss.png", "StM's loss"),
        ("training/dym_loss.png", "DyM's loss"),
        ("quality/static.svg", "raw StM samples (gate)"),
        ("quality/boxes.svg", "raw StM + DyM samples on a box layout (gate)"),
        ("boxes/boxes_000.svg", "a box layout and its starts"),
        ("plan.svg", "the plan from the demo's start"),
    ] {
        if track.root.join(file).is_file() {
            let _ = writeln!(s, "- {what}: [`{file}`]({file})");
        }
    }

    // Use.
    let dir = track.root.display();
    let _ = writeln!(s, "\n## Use\n");
    let _ = writeln!(
        s,
        "```sh\nrstp-server plan --track {dir} --svg plan.svg      # from the scene's start (or --start X,Y,YAW)\n\
         rstp-server demo --track {dir}                     # broker, service and the simulated car\n\
         rstp-server serve --track {dir} --broker mqtt://HOST:1883\n\
         rstp-server eval --track {dir} --planner rstp      # on starts/d_a.json\n\
         rstp-server track new --map {} --goal {:.3},{:.3},{:.3} --out {dir} --profile {}   # resumes; skips what is up to date\n```",
        settings.map_source, g.x, g.y, g.yaw, profile.label()
    );
    if profile.label() != "paper" {
        let _ = writeln!(
            s,
            "\nThe paper-sized models (10,000 demonstrations per kind, StM 100,000 and DyM 60,000 steps) need a GPU:\n\n\
             ```sh\nrstp-server track new --map {} --goal {:.3},{:.3},{:.3} --out {dir}-paper --profile paper --device cuda\n```",
            settings.map_source, g.x, g.y, g.yaw
        );
    }
    s
}

/// A step's sizes and what it measured.
fn detail(track: &Track, profile: &Profile, step: &str) -> String {
    let demos = |kind: &str| {
        read_json(&track.demos(kind).join("manifest.json"))
            .map(|v| {
                let u = |k: &str| v.get(k).and_then(serde_json::Value::as_u64).unwrap_or(0);
                format!("{} kept of {} attempts", u("count"), u("attempts"))
            })
            .unwrap_or_default()
    };
    let train = |name: &str, sizes: &super::profile::TrainSizes| {
        let last = read_json(&track.root.join("training").join(format!("{name}_losses.json")))
            .and_then(|v| v.get("losses")?.as_array()?.last()?.get(1)?.as_f64())
            .map(|l| format!(", last loss {l:.4}"))
            .unwrap_or_default();
        format!("{} steps at batch {}, channels {:?}{last}", sizes.steps, sizes.batch_size, sizes.channels)
    };
    match step {
        "starts" => format!("{} starts", profile.starts),
        "boxes" => format!("{} layouts x {} fair starts", profile.box_scenes, profile.box_starts),
        "demos-static" => demos("static"),
        "demos-dynamic" => demos("dynamic"),
        "train-stm" => train("stm", &profile.stm),
        "train-dym" => train("dym", &profile.dym),
        _ => String::new(),
    }
}
