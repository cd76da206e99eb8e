//! What several end-to-end test files share.
#![allow(dead_code, reason = "each test file that includes this module uses a part of it")]

use std::path::{Path, PathBuf};
use std::process::Command;

/// The shipped repository copied into `dir/models` (manifests, weights and serving profiles), to
/// change or break it.
pub fn copy_repository(dir: &Path) -> PathBuf {
    fn copy(a: &Path, b: &Path) {
        std::fs::create_dir_all(b).unwrap();
        for e in std::fs::read_dir(a).unwrap() {
            let e = e.unwrap();
            let (p, q) = (e.path(), b.join(e.file_name()));
            if p.is_dir() {
                copy(&p, &q);
            } else if p
                .extension()
                .is_some_and(|x| x == "json" || x == "safetensors" || x == "toml")
            {
                std::fs::copy(&p, &q).unwrap();
            }
        }
    }
    let to = dir.join("models");
    copy(&hint_engine::models::default_repository(), &to);
    to
}

/// `$HINT_PYTHON` (default `python3`) where it can `import` these modules (`imports`, Python
/// syntax). Where it cannot, the test is skipped with the import's own error and `advice`, unless
/// the environment sets `require` (CI does), where it fails.
pub fn python_with(imports: &str, require: &str, test: &str, advice: &str) -> Option<String> {
    let python = std::env::var("HINT_PYTHON").unwrap_or_else(|_| "python3".into());
    // The import's own error, if any, is the reason given; no traceback is printed.
    let why = match Command::new(&python).args(["-c", &format!("import {imports}")]).output() {
        Ok(o) if o.status.success() => return Some(python),
        Ok(o) => String::from_utf8_lossy(&o.stderr)
            .lines()
            .last()
            .unwrap_or("the import failed")
            .to_string(),
        Err(e) => format!("cannot run it: {e}"),
    };
    assert!(
        std::env::var(require).is_err(),
        "{require} is set but {python} has no {imports}: {why}"
    );
    eprintln!("SKIPPED: {test}: {python} has no {imports} ({why}); {advice}");
    None
}
