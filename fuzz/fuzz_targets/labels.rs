//! Any bytes through the label-image readers (NIfTI-1/2, gzipped or not,
//! NRRD) and, when they parse into a small image, the surface extraction:
//! typed errors only, never a panic or an allocation the header alone
//! asked for.
#![no_main]
use libfuzzer_sys::fuzz_target;
use roimesh::labels::{extract_surface, parse_label_image, ExtractOptions, LabelSelection};

fuzz_target!(|data: &[u8]| {
    if let Ok(image) = parse_label_image(data) {
        if image.voxel_count() <= 1 << 16 {
            let _ = extract_surface(&image, &LabelSelection::all(), &ExtractOptions::default());
        }
    }
});
