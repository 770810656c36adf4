//! Any bytes through the Stl surface reader and, when they parse, validation:
//! typed errors only, never a panic or a huge allocation.
#![no_main]
use libfuzzer_sys::fuzz_target;
use roimesh::surface::{parse_surface, validate, SurfaceFormat};

fuzz_target!(|data: &[u8]| {
    if let Ok(surface) = parse_surface(data, SurfaceFormat::Stl) {
        let _ = validate(surface);
    }
});
