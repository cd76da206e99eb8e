//! Rules of the house that a test can hold: no code of the engine or the service names a robot
//! (everything that makes one robot plan differently from another is its serving profile, data in
//! the model repository), and the shipped profiles are what the server serves.

use std::path::Path;

const ROBOTS: [&str; 9] = [
    "car",
    "car-lag",
    "car-limited",
    "car-right-only",
    "jackal",
    "jackal-limited",
    "kobuki",
    "drone-slow",
    "drone-fast",
];

/// Every `.rs` file under `dir` with its text up to its test module (`#[cfg(test)]`: tests come
/// last in a file here), skipping whole-file test modules (`tests.rs`).
fn production_code(dir: &Path, out: &mut Vec<(String, String)>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            production_code(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs")
            && p.file_name() != Some("tests.rs".as_ref())
        {
            let text = std::fs::read_to_string(&p).unwrap();
            let code = text.split("#[cfg(test)]").next().unwrap_or("").to_string();
            out.push((p.display().to_string(), code));
        }
    }
}

#[test]
fn no_code_of_the_engine_or_the_service_names_a_robot() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut files = Vec::new();
    for dir in ["engine/src", "server/src"] {
        production_code(&root.join(dir), &mut files);
    }
    assert!(files.len() > 30, "the sources were found");
    let mut found = Vec::new();
    for (path, code) in &files {
        for (n, line) in code.lines().enumerate() {
            for robot in ROBOTS {
                if line.contains(&format!("\"{robot}\"")) {
                    found.push(format!("{path}:{}: {}", n + 1, line.trim()));
                }
            }
        }
    }
    assert!(
        found.is_empty(),
        "robot names in code (they belong in serving profiles):\n{}",
        found.join("\n")
    );
}

#[test]
fn every_shipped_robot_has_a_profile_and_the_repository_reads_them() {
    let dir = hint_engine::models::default_repository();
    let repo =
        hint_format::repo::RepositoryFiles::read(&dir).expect("the shipped repository reads");
    for robot in ROBOTS {
        assert!(
            dir.join("dynamics").join(robot).join(hint_format::profile::PROFILE).exists(),
            "{robot} has a serving profile"
        );
        assert!(repo.profiles.contains_key(robot));
    }
    // The limited Jackal, the one robot planned in blocks, names the long model.
    assert_eq!(repo.profiles["jackal-limited"].block_perception(), Some("perception-long"));
    assert!(
        ROBOTS
            .iter()
            .filter(|r| **r != "jackal-limited")
            .all(|r| repo.profiles[*r].horizon.blocks == 1)
    );
}
