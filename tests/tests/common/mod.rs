//! What several end-to-end test files share.

use std::path::{Path, PathBuf};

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
