//! Replays the fuzz targets' saved corpus (`proto/fuzz/corpus/<target>/`: the seeds and every input
//! the fuzzer found that reached new code, minimised) through the same entry points the fuzzer
//! runs (`rstp_proto::fuzz`). A parser change that makes one of them panic fails here without a
//! fuzzer; `proto/fuzz/README.md` says how to fuzz for real and refresh the corpus.

use std::path::{Path, PathBuf};

fn corpus(target: &str) -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus").join(target);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    files
}

/// Runs `entry` on every corpus file of `target`; `at_least` guards against an emptied corpus.
fn replay(target: &str, at_least: usize, entry: fn(&[u8])) {
    let files = corpus(target);
    assert!(files.len() >= at_least, "{target}: {} corpus files, expected at least {at_least}", files.len());
    for f in &files {
        let data = std::fs::read(f).unwrap();
        if let Err(panic) = std::panic::catch_unwind(|| entry(&data)) {
            std::panic::resume_unwind(Box::new(format!("{target}: {} panics: {panic:?}", f.display())));
        }
    }
}

#[test]
fn wire_corpus_decodes_without_panic() {
    replay("wire", 10, rstp_proto::fuzz::wire);
}

#[test]
fn scene_corpus_loads_without_panic() {
    replay("scene", 5, rstp_proto::fuzz::scene);
}

#[test]
fn tpcap_corpus_parses_without_panic() {
    replay("tpcap", 1, rstp_proto::fuzz::tpcap);
}

#[test]
fn ros_map_corpus_loads_without_panic() {
    replay("ros_map", 1, rstp_proto::fuzz::ros_map);
}

/// The seeds are real inputs the parsers must accept (the protocol document's examples, the
/// shipped scenes, the lab map, the example map_server map): an entry point that rejected
/// everything would pass the replay above while fuzzing nothing.
#[test]
fn the_seeds_are_accepted() {
    use rstp_proto::map::{ros, tpcap};
    for f in corpus("scene").iter().filter(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("seed_"))) {
        let text = std::fs::read_to_string(f).unwrap();
        rstp_proto::Scene::from_toml(&text, &rstp_proto::fuzz::scene_path())
            .unwrap_or_else(|e| panic!("{}: {e}", f.display()));
    }
    let lab = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus/tpcap/seed_lab")).unwrap();
    tpcap::parse(&lab, "seed_lab").unwrap();
    let room = std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus/ros_map/seed_small_room")).unwrap();
    let nul = room.iter().position(|&b| b == 0).unwrap();
    let meta = ros::MapMeta::parse(std::str::from_utf8(&room[..nul]).unwrap()).unwrap();
    let m = ros::from_parts(&meta, &room[nul + 1..], PathBuf::from("small_room.pgm"), &ros::LoadOptions::default()).unwrap();
    assert!(!m.obstacles.polygons.is_empty());
    let mut decoded = 0;
    for f in corpus("wire").iter().filter(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("seed_"))) {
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
        assert!(ok, "{}: a seed message does not decode", f.display());
        decoded += 1;
    }
    assert!(decoded >= 5, "{decoded} seed messages");
}
