//! Bounded gzip reading: never more output than the header's voxels need.

use super::LabelError;
use std::io::Read;

/// Reads exactly `needed` bytes from `reader` (a gzip decoder), growing the
/// buffer with what actually arrives: a short stream is [`LabelError::Truncated`]
/// after allocating only what it held, and a bomb is cut at `needed`.
pub(crate) fn read_exactly(
    reader: &mut impl Read,
    needed: u64,
    format: &'static str,
    what: &'static str,
) -> Result<Vec<u8>, LabelError> {
    let mut out = Vec::new();
    reader
        .take(needed)
        .read_to_end(&mut out)
        .map_err(|e| LabelError::Decompress {
            format,
            message: e.to_string(),
        })?;
    if (out.len() as u64) < needed {
        return Err(LabelError::Truncated {
            format,
            what,
            needed,
            got: out.len() as u64,
        });
    }
    Ok(out)
}
