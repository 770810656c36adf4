//! A label image as the input: the organ's surface and the label RoIs'
//! surfaces made from it (see [`crate::labels`]), validated like any
//! surface read from a file.

use super::PipelineError;
use crate::labels::{extract, extract_surface_within};
use crate::surface::{validate_with, TriangleSurface, ValidSurface};

pub use crate::labels::extract::MAX_SMOOTHING_STEPS;
pub use crate::labels::{
    label_extension, parse_label_image, parse_label_image_within, read_label_image, Coordinates,
    ExtractOptions, LabelError, LabelImage, LabelImageReport, LabelRef, LabelSelection, Limits,
    LABEL_EXTENSIONS, MAX_LABEL_VOXELS,
};

/// The surfaces a label image gives.
#[derive(Clone, Debug)]
pub struct LabelSurfaces {
    pub surface: ValidSurface,
    /// One closed surface per label RoI asked for, in order.
    pub rois: Vec<TriangleSurface>,
    pub report: LabelImageReport,
    pub warnings: Vec<String>,
}

/// Makes the organ's surface from the `organ` labels and one RoI surface per
/// entry of `rois` (the RoI's index in the request, and its labels in the
/// same image). A RoI label the image lacks is [`PipelineError::InvalidRoi`]
/// with that index, so the error names the RoI as the request numbered it.
/// Each surface may have at most `limits.max_triangles` triangles.
pub fn surfaces_from_labels(
    image: &LabelImage,
    organ: &LabelSelection,
    rois: &[(usize, LabelSelection)],
    options: &ExtractOptions,
    limits: &Limits,
) -> Result<LabelSurfaces, PipelineError> {
    options
        .check()
        .map_err(|message| PipelineError::InvalidOption {
            field: "labels",
            message,
        })?;
    let started = std::time::Instant::now();
    let extraction = extract_surface_within(image, organ, options, limits)?;
    tracing::debug!(
        seconds = started.elapsed().as_secs_f64(),
        "labels: organ surface made"
    );
    let mut warnings = extraction.warnings;
    let surface =
        validate_with(extraction.surface, extract::guarantees_for(image)).map_err(|e| {
            PipelineError::InvalidSurface(format!("the surface of {}: {e}", organ.describe()))
        })?;
    tracing::debug!(
        seconds = started.elapsed().as_secs_f64(),
        "labels: organ surface validated"
    );
    let mut report = LabelImageReport::new(image, options, extraction.report);
    let mut roi_surfaces = Vec::with_capacity(rois.len());
    for (index, selection) in rois {
        let roi = extract_surface_within(image, selection, options, limits).map_err(|e| {
            PipelineError::InvalidRoi {
                index: *index,
                message: e.to_string(),
            }
        })?;
        warnings.extend(roi.warnings);
        report.rois.push(roi.report);
        roi_surfaces.push(roi.surface);
    }
    Ok(LabelSurfaces {
        surface,
        rois: roi_surfaces,
        report,
        warnings,
    })
}
