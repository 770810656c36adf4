//! The repair run (thesis 3.2.4, algorithms 1 and 2): the pipeline's entry to
//! [`crate::repair`], mapping the request's options and errors.

use super::{BoundaryMode, Outcome, PipelineError, Progress, RepairRequest};
use crate::repair::{repair, BoundaryNodes, RepairReport, RepairSettings};

/// Repairs the registered mesh of `request`: validity first, then quality below
/// `request.options.threshold`; the report holds the thesis' tables 4.2–4.7.
pub fn run_repair(
    request: &RepairRequest,
    progress: &Progress,
) -> Result<Outcome<RepairReport>, PipelineError> {
    request.options.check()?;
    let settings = RepairSettings {
        threshold: request.options.threshold,
        boundary: match request.options.boundary {
            BoundaryMode::Fixed => BoundaryNodes::Fixed,
            BoundaryMode::Slide => BoundaryNodes::Slide,
        },
        ..RepairSettings::default()
    };
    let mut mesh = request.mesh.clone();
    let report = repair(&mut mesh, &settings, progress)?;
    let annotations = crate::io::Annotations {
        units: request.options.units.clone(),
        job_id: None,
        displacement: displacement(&request.mesh, &mesh),
    };
    Ok(Outcome {
        mesh,
        report,
        annotations,
    })
}

/// Each node's displacement from `input` to `repaired` (the same nodes,
/// moved); `None` when their node counts differ.
pub fn displacement(
    input: &crate::mesh::VolumeMesh,
    repaired: &crate::mesh::VolumeMesh,
) -> Option<Vec<nalgebra::Vector3<f64>>> {
    (input.points.len() == repaired.points.len()).then(|| {
        input
            .points
            .iter()
            .zip(&repaired.points)
            .map(|(a, b)| b - a)
            .collect()
    })
}

/// Why a finished repair is not a valid mesh, if it is not: the invalid
/// cells left (a region that could not be untangled, typically because the
/// boundary was fixed), counted, with the regions the report lists.
pub fn unrepaired(report: &RepairReport) -> Option<String> {
    let invalid = report.after.invalid_cells;
    (invalid > 0).then(|| {
        format!(
            "{invalid} of {} cells are still invalid after the repair ({} validity regions not repaired{}); the report lists them",
            report.after.cells,
            report.validity.unrepaired.len(),
            if report.boundary == BoundaryNodes::Fixed {
                "; the boundary was fixed: \"boundary\": \"slide\" lets its nodes move along it"
            } else {
                ""
            }
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::Point;
    use crate::pipeline::RepairOptions;
    use crate::repair::synthetic::{hex_grid, lattice_index};

    #[test]
    fn run_repair_maps_options_and_errors() {
        let mut mesh = hex_grid(4, 4, 4, 1.0);
        mesh.points[lattice_index(4, 4, 2, 2, 2) as usize] += nalgebra::Vector3::new(1.2, 0.0, 0.0);
        let request = RepairRequest {
            mesh: mesh.clone(),
            options: RepairOptions {
                threshold: 5.0,
                boundary: BoundaryMode::Fixed,
                units: Some("mm".into()),
            },
        };
        let outcome = run_repair(&request, &Progress::silent()).unwrap();
        assert_eq!(outcome.report.boundary, BoundaryNodes::Fixed);
        assert_eq!(outcome.report.threshold, 5.0);
        assert!(outcome.report.before.invalid_cells > 0);
        assert_eq!(outcome.report.after.invalid_cells, 0);
        assert!(outcome.report.after.max_jacobian_ratio < 5.0);
        assert_ne!(outcome.mesh.points, mesh.points);
        let json = serde_json::to_value(&outcome.report).unwrap();
        assert_eq!(
            json["before"]["invalid_cells"],
            outcome.report.before.invalid_cells
        );

        let mut broken = mesh.clone();
        broken.points[3] = Point::new(f64::NAN, 0.0, 0.0);
        let request = RepairRequest {
            mesh: broken,
            options: RepairOptions::default(),
        };
        let err = run_repair(&request, &Progress::silent()).unwrap_err();
        assert_eq!(err.code(), "invalid_mesh");
        assert!(err.to_string().contains("node 3"), "{err}");
    }
}
