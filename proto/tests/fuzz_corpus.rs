//! Replays the fuzz targets' seeds (`proto/fuzz/seeds/<target>/`: real inputs) and saved corpus
//! (`proto/fuzz/corpus/<target>/`: every input the fuzzer kept because it reached new code,
//! minimised) through the same entry points the fuzzer runs (`rstp_proto::fuzz`). A parser change that makes one of them panic fails here without a
//! fuzzer; `proto/fuzz/README.md` says how to fuzz for real and refresh the corpus.

use std::path::{Path, PathBuf};

/// The files of `proto/fuzz/<kind>/<target>/` (`kind`: "seeds" or "corpus").
fn files(kind: &str, target: &str) -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz").join(kind).join(target);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    files
}

/// Runs `entry` on every seed and corpus file of `target`; `at_least` guards against an emptied
/// corpus.
fn replay(target: &str, at_least: usize, entry: fn(&[u8])) {
    let corpus = files("corpus", target);
    assert!(corpus.len() >= at_least, "{target}: {} corpus files, expected at least {at_least}", corpus.len());
    for f in files("seeds", target).iter().chain(&corpus) {
        let data = std::fs::read(f).unwrap();
        if let Err(panic) = std::panic::catch_unwind(|| entry(&data)) {
            std::panic::resume_unwind(Box::new(format!("{target}: {} panics: {panic:?}", f.display())));
        }
    }
}

#[test]
fn wire_corpus_decodes_without_panic() {
    replay("wire", 100, rstp_proto::fuzz::wire);
}

#[test]
fn scene_corpus_loads_without_panic() {
    replay("scene", 100, rstp_proto::fuzz::scene);
}

#[test]
fn tpcap_corpus_parses_without_panic() {
    replay("tpcap", 50, rstp_proto::fuzz::tpcap);
}

#[test]
fn ros_map_corpus_loads_without_panic() {
    replay("ros_map", 100, rstp_proto::fuzz::ros_map);
}

/// The seeds are real inputs the parsers must accept (the protocol document's examples, the
/// shipped scenes, the lab map, the example map_server map): an entry point that rejected
/// everything would pass the replay above while fuzzing nothing.
#[test]
fn the_seeds_are_accepted() {
    use rstp_proto::map::{ros, tpcap};
    let scenes = files("seeds", "scene");
    assert!(scenes.len() >= 5);
    for f in &scenes {
        let text = std::fs::read_to_string(f).unwrap();
        rstp_proto::Scene::from_toml(&text, &rstp_proto::fuzz::scene_path())
            .unwrap_or_else(|e| panic!("{}: {e}", f.display()));
    }
    for f in files("seeds", "tpcap") {
        tpcap::parse(&std::fs::read_to_string(&f).unwrap(), "seed").unwrap_or_else(|e| panic!("{}: {e}", f.display()));
    }
    let room = std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds/ros_map/small_room")).unwrap();
    let nul = room.iter().position(|&b| b == 0).unwrap();
    let meta = ros::MapMeta::parse(std::str::from_utf8(&room[..nul]).unwrap()).unwrap();
    let m = ros::from_parts(&meta, &room[nul + 1..], PathBuf::from("small_room.pgm"), &ros::LoadOptions::default()).unwrap();
    assert!(!m.obstacles.polygons.is_empty());
    let mut decoded = 0;
    for f in &files("seeds", "wire") {
        let data = std::fs::read(f).unwrap();
        let body = &data[1..];
        let ok = match data[0] % 6 {
            0 => rstp_proto::wire::decode::<rstp_proto::wire::PoseMsg>(body).is_ok(),
            1 => rstp_proto::wire::decode::<rstp_proto::wire::ObstaclesMsg>(body).is_ok(),
            2 => rstp_proto::wire::decode::<rstp_proto::wire::PlanRequest>(body).is_ok(),
            3 => rstp_proto::wire::decode::<rstp_proto::wire::PlanMsg>(body).is_ok(),
            4 => rstp_proto::wire::decode::<rstp_proto::wire::StatusMsg>(body).is_ok(),
            _ => continue,
        };
        // (The protocol document's examples: an example that no longer decodes is a finding too.)
        assert!(ok, "{}: a seed message does not decode", f.display());
        decoded += 1;
    }
    assert!(decoded >= 5, "{decoded} seed messages");
}
