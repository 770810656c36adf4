//! The quality report of a volume mesh: what `roimesh quality` prints and jobs serve.
//!
//! It gathers the figures the thesis reports: table 4.1's classes, the rows of tables
//! 4.2–4.7 (elements with Jac_ratio < 0 and ≥ threshold, min and max Jac_ratio, worst WF),
//! table 4.8 per cell type (count, volume share, mean and worst ARC), plus Verdict's
//! scaled Jacobian (what VTK, ParaView and Cubit show) and two histograms.
//!
//! Non-finite numbers (an infinite ARC, a −∞ Jacobian ratio, NaN for "no cells") are
//! written as the strings `"inf"`, `"-inf"` and `"nan"`, since JSON has no such numbers;
//! reading accepts them back.

use crate::mesh::{CellKind, TopologyError, VolumeMesh};
use crate::quality::cell::{evaluate_cell, CellClass, CellQuality};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Cells per unit of parallel work. Aggregates are summed in this fixed grouping and then
/// in chunk order, so the report is bit-for-bit the same for any number of threads.
const CHUNK: usize = 8192;

/// Upper edges of the scaled-Jacobian histogram bins: (−∞, 0], (0, 0.1], …, (0.9, 1], (1, ∞).
const SCALED_JACOBIAN_EDGES: [f64; 11] = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0];
/// Lower edges of the Jacobian-ratio histogram bins: (−∞, 0) invalid, then [1, 2), [2, 5),
/// [5, 10), [10, 30), [30, 100), [100, 1000), [1000, ∞].
const JACOBIAN_RATIO_EDGES: [f64; 7] = [1.0, 2.0, 5.0, 10.0, 30.0, 100.0, 1000.0];

/// The quality report of a mesh. See the module documentation for the thesis' tables.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct QualityReport {
    /// Number of nodes.
    pub nodes: usize,
    /// Number of cells.
    pub elements: usize,
    /// The Jacobian ratio at or above which a valid cell is poor (ANSYS: 30).
    #[serde(with = "extended_f64")]
    pub threshold: f64,
    /// Cells with det J ≤ 0 at some corner; the same cells have Jac_ratio < 0
    /// (tables 4.2–4.7, first row; table 4.1 "invalid").
    pub invalid_elements: usize,
    /// Valid cells with Jac_ratio ≥ `threshold` (tables 4.2–4.7, second row; "bad quality").
    pub poor_elements: usize,
    /// Valid cells with Jac_ratio < `threshold`.
    pub good_elements: usize,
    /// The smallest cell Jacobian ratio (tables' "min Jac_ratio"; negative if any cell is
    /// invalid); NaN without cells.
    #[serde(with = "extended_f64")]
    pub min_jacobian_ratio: f64,
    /// The largest cell Jacobian ratio (tables' "max Jac_ratio"); NaN without cells.
    #[serde(with = "extended_f64")]
    pub max_jacobian_ratio: f64,
    /// The largest warping factor of any quadrilateral face (tables' "worst WF"); 0 when
    /// the mesh has no quadrilateral faces.
    #[serde(with = "extended_f64")]
    pub worst_warping_factor: f64,
    /// The smallest Verdict scaled Jacobian; NaN without cells.
    #[serde(with = "extended_f64")]
    pub min_scaled_jacobian: f64,
    /// Cells VTK calls inverted: scaled Jacobian ≤ 0 (pyramids report 0 when inverted).
    pub inverted_by_scaled_jacobian: usize,
    /// Cells whose signed volume is ≤ 0.
    pub nonpositive_volume: usize,
    /// Σ |cell volume|.
    #[serde(with = "extended_f64")]
    pub total_volume: f64,
    /// Per cell type; types that do not occur are absent.
    pub by_type: BTreeMap<CellKind, TypeReport>,
    pub histogram: Histograms,
}

/// The figures of one cell type (table 4.8 and more).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TypeReport {
    pub count: usize,
    /// Σ |volume| of this type over Σ |volume| of the mesh (table 4.8's "Volume").
    #[serde(with = "extended_f64")]
    pub volume_fraction: f64,
    /// Σ |volume| of this type.
    #[serde(with = "extended_f64")]
    pub volume: f64,
    /// Cells with det J ≤ 0 at some corner.
    pub invalid: usize,
    /// Valid cells with Jac_ratio ≥ the threshold.
    pub poor: usize,
    /// Cells with scaled Jacobian ≤ 0 (VTK's notion of inverted).
    pub inverted_by_scaled_jacobian: usize,
    /// Cells with signed volume ≤ 0.
    pub nonpositive_volume: usize,
    pub scaled_jacobian: ScaledJacobianStats,
    pub jacobian_ratio: RangeStats,
    pub aspect_ratio: AspectRatioStats,
    /// The largest warping factor of this type's quadrilateral faces (0 for tetrahedra).
    #[serde(with = "extended_f64")]
    pub worst_warping_factor: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScaledJacobianStats {
    #[serde(with = "extended_f64")]
    pub min: f64,
    /// The plain mean, as vtkMeshQuality's aggregate (Verdict's 10³⁰ sentinel for a cell
    /// with a zero-length edge is averaged in, as VTK does).
    #[serde(with = "extended_f64")]
    pub mean: f64,
    #[serde(with = "extended_f64")]
    pub max: f64,
    /// This type's cells in the bins of [`Histograms::scaled_jacobian`]
    /// (what the job page draws).
    #[serde(default)]
    pub histogram: Vec<Bin>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RangeStats {
    #[serde(with = "extended_f64")]
    pub min: f64,
    #[serde(with = "extended_f64")]
    pub max: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AspectRatioStats {
    /// Mean ARC over the cells where it is finite (table 4.8's mean ar).
    #[serde(with = "extended_f64")]
    pub mean: f64,
    /// The worst ARC (table 4.8's worst ar; "inf" for a flat or inverted tetrahedron, as
    /// table 4.12 reports).
    #[serde(with = "extended_f64")]
    pub max: f64,
    /// Cells whose ARC is infinite (left out of the mean).
    pub infinite: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Histograms {
    /// Bins (−∞, 0], (0, 0.1], …, (0.9, 1], (1, ∞): `from` exclusive, `to` inclusive.
    pub scaled_jacobian: Vec<Bin>,
    /// Bins (−∞, 0) (invalid cells), [1, 2), [2, 5), [5, 10), [10, 30), [30, 100),
    /// [100, 1000), [1000, ∞]: `from` inclusive, `to` exclusive.
    pub jacobian_ratio: Vec<Bin>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Bin {
    #[serde(with = "extended_f64")]
    pub from: f64,
    #[serde(with = "extended_f64")]
    pub to: f64,
    pub count: usize,
}

/// Why a mesh or a threshold cannot be evaluated.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum QualityError {
    #[error(transparent)]
    Topology(#[from] TopologyError),
    #[error("the poor-quality Jacobian ratio threshold must be a finite number ≥ 1, got {0}")]
    Threshold(f64),
}

impl QualityReport {
    /// Evaluates every cell (in parallel) and aggregates. The mesh's node indices must be
    /// in range, as [`VolumeMesh::check_topology`] ensures (every reader calls it); use
    /// [`QualityReport::try_evaluate`] for a mesh of unknown origin.
    pub fn evaluate(mesh: &VolumeMesh, threshold: f64) -> QualityReport {
        let partials: Vec<Accumulator> = mesh
            .cells
            .par_chunks(CHUNK)
            .map(|chunk| {
                let mut acc = Accumulator::default();
                for cell in chunk {
                    let corners = mesh.cell_points(cell);
                    acc.add(&evaluate_cell(cell.kind, corners.points(), threshold));
                }
                acc
            })
            .collect();
        Self::finish(partials, mesh.points.len(), threshold)
    }

    /// [`QualityReport::evaluate`] after checking the topology and the threshold.
    pub fn try_evaluate(mesh: &VolumeMesh, threshold: f64) -> Result<QualityReport, QualityError> {
        if !threshold.is_finite() || threshold < 1.0 {
            return Err(QualityError::Threshold(threshold));
        }
        mesh.check_topology()?;
        Ok(Self::evaluate(mesh, threshold))
    }

    /// The report of cells already evaluated (by [`crate::quality::evaluate_cells`] with
    /// the same `threshold`); equal to [`QualityReport::evaluate`] on their mesh.
    pub fn from_cells(cells: &[CellQuality], nodes: usize, threshold: f64) -> QualityReport {
        let partials: Vec<Accumulator> = cells
            .par_chunks(CHUNK)
            .map(|chunk| {
                let mut acc = Accumulator::default();
                for q in chunk {
                    acc.add(q);
                }
                acc
            })
            .collect();
        Self::finish(partials, nodes, threshold)
    }

    fn finish(partials: Vec<Accumulator>, nodes: usize, threshold: f64) -> QualityReport {
        let mut total = Accumulator::default();
        for part in &partials {
            total.merge(part);
        }
        let total_volume: f64 = total.by_kind.iter().map(|k| k.abs_volume).sum();
        let mut all = KindAccumulator::default();
        for k in &total.by_kind {
            all.merge(k);
        }
        let mut by_type = BTreeMap::new();
        for (kind, acc) in CellKind::ALL.iter().zip(kind_slots(&total.by_kind)) {
            if acc.count > 0 {
                by_type.insert(*kind, acc.type_report(total_volume));
            }
        }
        let nan_if_empty = |v: f64| if all.count == 0 { f64::NAN } else { v };
        QualityReport {
            nodes,
            elements: all.count,
            threshold,
            invalid_elements: all.invalid,
            poor_elements: all.poor,
            good_elements: all.count - all.invalid - all.poor,
            min_jacobian_ratio: nan_if_empty(all.jacobian_ratio_min),
            max_jacobian_ratio: nan_if_empty(all.jacobian_ratio_max),
            worst_warping_factor: all.warping_max,
            min_scaled_jacobian: nan_if_empty(all.scaled_jacobian_min),
            inverted_by_scaled_jacobian: all.scaled_jacobian_nonpositive,
            nonpositive_volume: all.volume_nonpositive,
            total_volume,
            by_type,
            histogram: Histograms {
                scaled_jacobian: scaled_jacobian_bins(&all.scaled_jacobian_histogram),
                jacobian_ratio: jacobian_ratio_bins(&all.jacobian_ratio_histogram),
            },
        }
    }
}

/// The per-kind accumulators in the order of [`CellKind::ALL`].
fn kind_slots(by_kind: &[KindAccumulator; 4]) -> impl Iterator<Item = &KindAccumulator> {
    CellKind::ALL.iter().map(move |k| &by_kind[slot(*k)])
}

fn slot(kind: CellKind) -> usize {
    match kind {
        CellKind::Hexahedron => 0,
        CellKind::Prism => 1,
        CellKind::Pyramid => 2,
        CellKind::Tetrahedron => 3,
    }
}

#[derive(Clone, Debug, Default)]
struct Accumulator {
    by_kind: [KindAccumulator; 4],
}

impl Accumulator {
    fn add(&mut self, q: &CellQuality) {
        self.by_kind[slot(q.kind)].add(q);
    }
    fn merge(&mut self, other: &Accumulator) {
        for (a, b) in self.by_kind.iter_mut().zip(&other.by_kind) {
            a.merge(b);
        }
    }
}

#[derive(Clone, Debug)]
struct KindAccumulator {
    count: usize,
    abs_volume: f64,
    invalid: usize,
    poor: usize,
    scaled_jacobian_nonpositive: usize,
    volume_nonpositive: usize,
    scaled_jacobian_min: f64,
    scaled_jacobian_max: f64,
    scaled_jacobian_sum: f64,
    jacobian_ratio_min: f64,
    jacobian_ratio_max: f64,
    aspect_ratio_finite_sum: f64,
    aspect_ratio_finite: usize,
    aspect_ratio_infinite: usize,
    aspect_ratio_max: f64,
    warping_max: f64,
    scaled_jacobian_histogram: [usize; SCALED_JACOBIAN_EDGES.len() + 1],
    jacobian_ratio_histogram: [usize; JACOBIAN_RATIO_EDGES.len() + 1],
}

impl Default for KindAccumulator {
    fn default() -> Self {
        KindAccumulator {
            count: 0,
            abs_volume: 0.0,
            invalid: 0,
            poor: 0,
            scaled_jacobian_nonpositive: 0,
            volume_nonpositive: 0,
            scaled_jacobian_min: f64::INFINITY,
            scaled_jacobian_max: f64::NEG_INFINITY,
            scaled_jacobian_sum: 0.0,
            jacobian_ratio_min: f64::INFINITY,
            jacobian_ratio_max: f64::NEG_INFINITY,
            aspect_ratio_finite_sum: 0.0,
            aspect_ratio_finite: 0,
            aspect_ratio_infinite: 0,
            aspect_ratio_max: f64::NEG_INFINITY,
            warping_max: 0.0,
            scaled_jacobian_histogram: [0; SCALED_JACOBIAN_EDGES.len() + 1],
            jacobian_ratio_histogram: [0; JACOBIAN_RATIO_EDGES.len() + 1],
        }
    }
}

impl KindAccumulator {
    fn add(&mut self, q: &CellQuality) {
        self.count += 1;
        self.abs_volume += q.volume.abs();
        match q.class {
            CellClass::Invalid => self.invalid += 1,
            CellClass::Poor => self.poor += 1,
            CellClass::Good => {}
        }
        if q.scaled_jacobian <= 0.0 {
            self.scaled_jacobian_nonpositive += 1;
        }
        if q.volume <= 0.0 {
            self.volume_nonpositive += 1;
        }
        self.scaled_jacobian_min = self.scaled_jacobian_min.min(q.scaled_jacobian);
        self.scaled_jacobian_max = self.scaled_jacobian_max.max(q.scaled_jacobian);
        self.scaled_jacobian_sum += q.scaled_jacobian;
        self.jacobian_ratio_min = self.jacobian_ratio_min.min(q.jacobian_ratio);
        self.jacobian_ratio_max = self.jacobian_ratio_max.max(q.jacobian_ratio);
        if q.aspect_ratio.is_finite() {
            self.aspect_ratio_finite_sum += q.aspect_ratio;
            self.aspect_ratio_finite += 1;
        } else {
            self.aspect_ratio_infinite += 1;
        }
        self.aspect_ratio_max = self.aspect_ratio_max.max(q.aspect_ratio);
        self.warping_max = self.warping_max.max(q.worst_warping_factor);
        // (from, to] bins: the first upper edge ≥ the value. A perfect cell's
        // scaled Jacobian comes out as 1 + 2e-16: round-off, not the (1, ∞)
        // bin that holds Verdict's sentinel for a cell with a zero-length edge.
        let sj = if (q.scaled_jacobian - 1.0).abs() <= 1e-9 {
            1.0
        } else {
            q.scaled_jacobian
        };
        let sj_bin = SCALED_JACOBIAN_EDGES
            .iter()
            .position(|&edge| sj <= edge)
            .unwrap_or(SCALED_JACOBIAN_EDGES.len());
        self.scaled_jacobian_histogram[sj_bin] += 1;
        // [from, to) bins: bin 0 holds the negative (invalid) ratios.
        let jr_bin = if q.jacobian_ratio < 0.0 {
            0
        } else {
            JACOBIAN_RATIO_EDGES
                .iter()
                .rposition(|&edge| q.jacobian_ratio >= edge)
                .map_or(1, |i| i + 1)
        };
        self.jacobian_ratio_histogram[jr_bin] += 1;
    }

    fn merge(&mut self, o: &KindAccumulator) {
        self.count += o.count;
        self.abs_volume += o.abs_volume;
        self.invalid += o.invalid;
        self.poor += o.poor;
        self.scaled_jacobian_nonpositive += o.scaled_jacobian_nonpositive;
        self.volume_nonpositive += o.volume_nonpositive;
        self.scaled_jacobian_min = self.scaled_jacobian_min.min(o.scaled_jacobian_min);
        self.scaled_jacobian_max = self.scaled_jacobian_max.max(o.scaled_jacobian_max);
        self.scaled_jacobian_sum += o.scaled_jacobian_sum;
        self.jacobian_ratio_min = self.jacobian_ratio_min.min(o.jacobian_ratio_min);
        self.jacobian_ratio_max = self.jacobian_ratio_max.max(o.jacobian_ratio_max);
        self.aspect_ratio_finite_sum += o.aspect_ratio_finite_sum;
        self.aspect_ratio_finite += o.aspect_ratio_finite;
        self.aspect_ratio_infinite += o.aspect_ratio_infinite;
        self.aspect_ratio_max = self.aspect_ratio_max.max(o.aspect_ratio_max);
        self.warping_max = self.warping_max.max(o.warping_max);
        for (a, b) in self
            .scaled_jacobian_histogram
            .iter_mut()
            .zip(&o.scaled_jacobian_histogram)
        {
            *a += b;
        }
        for (a, b) in self
            .jacobian_ratio_histogram
            .iter_mut()
            .zip(&o.jacobian_ratio_histogram)
        {
            *a += b;
        }
    }

    fn type_report(&self, total_volume: f64) -> TypeReport {
        TypeReport {
            count: self.count,
            volume_fraction: if total_volume > 0.0 {
                self.abs_volume / total_volume
            } else {
                0.0
            },
            volume: self.abs_volume,
            invalid: self.invalid,
            poor: self.poor,
            inverted_by_scaled_jacobian: self.scaled_jacobian_nonpositive,
            nonpositive_volume: self.volume_nonpositive,
            scaled_jacobian: ScaledJacobianStats {
                min: self.scaled_jacobian_min,
                mean: self.scaled_jacobian_sum / self.count as f64,
                max: self.scaled_jacobian_max,
                histogram: scaled_jacobian_bins(&self.scaled_jacobian_histogram),
            },
            jacobian_ratio: RangeStats {
                min: self.jacobian_ratio_min,
                max: self.jacobian_ratio_max,
            },
            aspect_ratio: AspectRatioStats {
                mean: if self.aspect_ratio_finite > 0 {
                    self.aspect_ratio_finite_sum / self.aspect_ratio_finite as f64
                } else {
                    f64::NAN
                },
                max: self.aspect_ratio_max,
                infinite: self.aspect_ratio_infinite,
            },
            worst_warping_factor: self.warping_max,
        }
    }
}

fn scaled_jacobian_bins(counts: &[usize]) -> Vec<Bin> {
    let mut from = f64::NEG_INFINITY;
    let mut bins = Vec::with_capacity(counts.len());
    for (i, &count) in counts.iter().enumerate() {
        let to = SCALED_JACOBIAN_EDGES
            .get(i)
            .copied()
            .unwrap_or(f64::INFINITY);
        bins.push(Bin { from, to, count });
        from = to;
    }
    bins
}

fn jacobian_ratio_bins(counts: &[usize]) -> Vec<Bin> {
    let mut bins = vec![Bin {
        from: f64::NEG_INFINITY,
        to: 0.0,
        count: counts[0],
    }];
    for (i, &count) in counts.iter().enumerate().skip(1) {
        bins.push(Bin {
            from: JACOBIAN_RATIO_EDGES[i - 1],
            to: JACOBIAN_RATIO_EDGES
                .get(i)
                .copied()
                .unwrap_or(f64::INFINITY),
            count,
        });
    }
    bins
}

/// Serde for f64 that keeps ±∞ and NaN: finite values as JSON numbers, the others as
/// the strings "inf", "-inf", "nan".
pub mod extended_f64 {
    use serde::{de, Deserializer, Serializer};
    use std::fmt;

    pub fn serialize<S: Serializer>(value: &f64, serializer: S) -> Result<S::Ok, S::Error> {
        if value.is_finite() {
            serializer.serialize_f64(*value)
        } else if value.is_nan() {
            serializer.serialize_str("nan")
        } else if *value > 0.0 {
            serializer.serialize_str("inf")
        } else {
            serializer.serialize_str("-inf")
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(deserializer: D) -> Result<f64, D::Error> {
        struct Visitor;
        impl de::Visitor<'_> for Visitor {
            type Value = f64;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a number or one of \"inf\", \"-inf\", \"nan\"")
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<f64, E> {
                Ok(v)
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<f64, E> {
                Ok(v as f64)
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<f64, E> {
                Ok(v as f64)
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<f64, E> {
                match v {
                    "inf" => Ok(f64::INFINITY),
                    "-inf" => Ok(f64::NEG_INFINITY),
                    "nan" => Ok(f64::NAN),
                    other => Err(E::invalid_value(de::Unexpected::Str(other), &self)),
                }
            }
        }
        deserializer.deserialize_any(Visitor)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{Cell, Point};
    use crate::quality::cell::{evaluate_cells, DEFAULT_POOR_THRESHOLD};

    /// A 2×1×1 block of unit cubes: the left one a hexahedron, the right one split into
    /// two prisms, plus a pyramid on top of the hexahedron and an inverted tetrahedron.
    fn mixed_mesh() -> VolumeMesh {
        let p = |x, y, z| Point::new(x, y, z);
        let mut points = Vec::new();
        for z in 0..2 {
            for y in 0..2 {
                for x in 0..3 {
                    points.push(p(x as f64, y as f64, z as f64));
                }
            }
        }
        let id = |x: u32, y: u32, z: u32| x + 3 * y + 6 * z;
        points.push(p(0.5, 0.5, 1.5)); // apex, 12
        points.push(p(5., 5., 5.)); // tet nodes 13..16
        points.push(p(6., 5., 5.));
        points.push(p(5., 6., 5.));
        points.push(p(5., 5., 6.));
        let cells = vec![
            Cell::hex([
                id(0, 0, 0),
                id(1, 0, 0),
                id(1, 1, 0),
                id(0, 1, 0),
                id(0, 0, 1),
                id(1, 0, 1),
                id(1, 1, 1),
                id(0, 1, 1),
            ]),
            Cell::prism([
                id(1, 0, 0),
                id(2, 0, 0),
                id(2, 1, 0),
                id(1, 0, 1),
                id(2, 0, 1),
                id(2, 1, 1),
            ]),
            Cell::prism([
                id(1, 0, 0),
                id(2, 1, 0),
                id(1, 1, 0),
                id(1, 0, 1),
                id(2, 1, 1),
                id(1, 1, 1),
            ]),
            Cell::pyramid([id(0, 0, 1), id(1, 0, 1), id(1, 1, 1), id(0, 1, 1), 12]),
            Cell::tet([13, 15, 14, 16]),
        ];
        VolumeMesh::new(points, cells)
    }

    #[test]
    fn report_counts_and_per_type_figures() {
        let mesh = mixed_mesh();
        let report = QualityReport::evaluate(&mesh, DEFAULT_POOR_THRESHOLD);
        assert_eq!(report.nodes, 17);
        assert_eq!(report.elements, 5);
        assert_eq!(report.invalid_elements, 1);
        assert_eq!(report.poor_elements, 0);
        assert_eq!(report.good_elements, 4);
        assert_eq!(report.inverted_by_scaled_jacobian, 1);
        assert_eq!(report.nonpositive_volume, 1);
        assert_eq!(report.min_jacobian_ratio, f64::NEG_INFINITY);
        assert_eq!(report.worst_warping_factor, 0.0);
        // Volumes: 1 + 2 · 1/2 + 1/6 + 1/6.
        assert!((report.total_volume - (2.0 + 1.0 / 3.0)).abs() < 1e-12);
        let hex = &report.by_type[&CellKind::Hexahedron];
        assert_eq!(hex.count, 1);
        assert!((hex.volume_fraction - 1.0 / (2.0 + 1.0 / 3.0)).abs() < 1e-12);
        assert_eq!(hex.scaled_jacobian.min, 1.0);
        assert_eq!(hex.aspect_ratio.max, 1.0);
        let prism = &report.by_type[&CellKind::Prism];
        assert_eq!(prism.count, 2);
        assert!((prism.aspect_ratio.mean - 1.0).abs() < 1e-12);
        let pyramid = &report.by_type[&CellKind::Pyramid];
        assert!((pyramid.scaled_jacobian.min - (2.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert!((pyramid.aspect_ratio.max - 2.0).abs() < 1e-12);
        let tet = &report.by_type[&CellKind::Tetrahedron];
        assert_eq!(tet.invalid, 1);
        assert_eq!(tet.aspect_ratio.infinite, 1);
        assert_eq!(tet.aspect_ratio.max, f64::INFINITY);
        let fractions: f64 = report.by_type.values().map(|t| t.volume_fraction).sum();
        assert!((fractions - 1.0).abs() < 1e-12);
        // Histograms hold every cell.
        let sj: usize = report
            .histogram
            .scaled_jacobian
            .iter()
            .map(|b| b.count)
            .sum();
        let jr: usize = report
            .histogram
            .jacobian_ratio
            .iter()
            .map(|b| b.count)
            .sum();
        assert_eq!((sj, jr), (5, 5));
        assert_eq!(report.histogram.scaled_jacobian[0].count, 1);
        assert_eq!(report.histogram.jacobian_ratio[0].count, 1);
        // The right prisms (every corner det J = 2·area·height), the cube and the pyramid
        // are perfect elements: ratio 1.
        assert_eq!(report.histogram.jacobian_ratio[1].count, 4);
        // Per type, the same bins: the inverted tetrahedron in (−∞, 0], the cube in (0.9, 1].
        assert_eq!(tet.scaled_jacobian.histogram[0].count, 1);
        assert_eq!(hex.scaled_jacobian.histogram[10].count, 1);
        assert_eq!(hex.scaled_jacobian.histogram[10].to, 1.0);
    }

    #[test]
    fn a_perfect_cell_off_by_round_off_stays_in_the_top_bin() {
        // Rotated and shifted unit cubes: their scaled Jacobian is 1 up to
        // round-off, above 1 for some (1 + 2e-16).
        let corners = [
            (0., 0., 0.),
            (1., 0., 0.),
            (1., 1., 0.),
            (0., 1., 0.),
            (0., 0., 1.),
            (1., 0., 1.),
            (1., 1., 1.),
            (0., 1., 1.),
        ];
        let mut above_one = 0;
        for k in 0..64 {
            let k = k as f64;
            let rotation = nalgebra::Rotation3::from_euler_angles(0.1 * k, 0.17 * k, 0.23 * k);
            let points = corners
                .iter()
                .map(|&(x, y, z)| rotation * Point::new(x + 0.37 * k, y, z))
                .collect();
            let mesh = VolumeMesh::new(points, vec![Cell::hex([0, 1, 2, 3, 4, 5, 6, 7])]);
            let report = QualityReport::evaluate(&mesh, DEFAULT_POOR_THRESHOLD);
            let sj = report.min_scaled_jacobian;
            assert!((sj - 1.0).abs() < 1e-12, "{sj}");
            above_one += usize::from(sj > 1.0);
            assert_eq!(report.histogram.scaled_jacobian[10].count, 1, "{sj:e}");
            assert_eq!(report.histogram.scaled_jacobian[11].count, 0, "{sj:e}");
        }
        assert!(
            above_one > 0,
            "no cube came out above 1: the case is not tested"
        );
    }

    #[test]
    fn absent_types_are_left_out_and_json_round_trips() {
        let mut mesh = mixed_mesh();
        mesh.cells
            .retain(|c| c.kind == CellKind::Hexahedron || c.kind == CellKind::Tetrahedron);
        let report = QualityReport::evaluate(&mesh, DEFAULT_POOR_THRESHOLD);
        let json = serde_json::to_value(&report).unwrap();
        let by_type = json["by_type"].as_object().unwrap();
        let keys: Vec<&str> = by_type.keys().map(|k| k.as_str()).collect();
        assert_eq!(keys, ["hexahedron", "tetrahedron"]);
        assert_eq!(json["by_type"]["tetrahedron"]["aspect_ratio"]["max"], "inf");
        assert_eq!(json["min_jacobian_ratio"], "-inf");
        for key in [
            "nodes",
            "elements",
            "invalid_elements",
            "poor_elements",
            "worst_warping_factor",
        ] {
            assert!(json.get(key).is_some(), "{key}");
        }
        assert_eq!(
            json["by_type"]["tetrahedron"]["aspect_ratio"]["mean"],
            "nan"
        );
        let text = serde_json::to_string(&report).unwrap();
        let back: QualityReport = serde_json::from_str(&text).unwrap();
        // NaN ≠ NaN, so compare the serialised forms.
        assert_eq!(serde_json::to_string(&back).unwrap(), text);
    }

    #[test]
    fn report_is_independent_of_thread_count_and_equals_from_cells() {
        // Enough cells for several chunks.
        let base = mixed_mesh();
        let mut mesh = base.clone();
        for k in 1..5000u32 {
            let shift = base.points.len() as u32 * k;
            let offset = nalgebra::Vector3::new(10.0 * k as f64, 0.0, 0.0);
            mesh.points
                .extend(base.points.iter().map(|q| q + offset * 1.0001));
            for c in &base.cells {
                let nodes: Vec<u32> = c.nodes().iter().map(|n| n + shift).collect();
                mesh.cells.push(Cell::new(c.kind, &nodes).unwrap());
            }
        }
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let three = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        let a = one.install(|| QualityReport::evaluate(&mesh, 30.0));
        let b = three.install(|| QualityReport::evaluate(&mesh, 30.0));
        assert_eq!(
            serde_json::to_string(&a).unwrap(),
            serde_json::to_string(&b).unwrap()
        );
        let cells = evaluate_cells(&mesh, 30.0);
        let c = QualityReport::from_cells(&cells, mesh.points.len(), 30.0);
        assert_eq!(
            serde_json::to_string(&a).unwrap(),
            serde_json::to_string(&c).unwrap()
        );
        assert_eq!(a.elements, 25_000);
    }

    #[test]
    fn bad_threshold_and_topology_are_typed_errors() {
        let mut mesh = mixed_mesh();
        for bad in [f64::NAN, f64::INFINITY, 0.5] {
            assert!(matches!(
                QualityReport::try_evaluate(&mesh, bad),
                Err(QualityError::Threshold(_))
            ));
        }
        mesh.cells.push(Cell::tet([0, 1, 2, 99]));
        assert_eq!(
            QualityReport::try_evaluate(&mesh, 30.0),
            Err(QualityError::Topology(TopologyError::NodeOutOfRange {
                cell: 5,
                node: 99,
                nodes: 17
            }))
        );
    }
}
