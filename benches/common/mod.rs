//! What the benchmarks that read the real anatomical surfaces share.

use std::path::PathBuf;

/// Where `cortex.off` and the other reference inputs are: `$ROIMESH_DATA`,
/// else the first of `../shared/data`, `../../shared/data`,
/// `/work/shared/data` that holds it.
pub fn data_dir() -> Option<PathBuf> {
    if let Ok(d) = std::env::var("ROIMESH_DATA") {
        return Some(PathBuf::from(d));
    }
    ["../shared/data", "../../shared/data", "/work/shared/data"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.join("cortex.off").exists())
}
