//! Mechanical relaxation (thesis 3.3.7, algorithm 3, after Bucki et al.).
//!
//! The mesh is a linear elastic body of compressible material (Poisson ratio
//! 0.3, as the thesis chose so that it can be compressed). The boundary nodes
//! are driven to their projections in MAX_STEP equal steps; in each step the
//! inner nodes take the displacement that puts the body in equilibrium (an
//! incremental, updated-geometry linear solve). Cells whose quality falls
//! below the target and got worse in the step have their Young's modulus
//! doubled, up to a cap, and the step is redone from the same start, as
//! algorithm 3's do-while loop does.
//!
//! The mechanical model is made of tetrahedra only (4.3.2: "a tetrahedralization
//! of the entire mesh can congruently be done"); the non-tetrahedral cells are
//! cut virtually for the model, without changing the mesh.
//!
//! The solver is conjugate gradients with a block-Jacobi (3 × 3) preconditioner
//! on a block-CSR matrix, hand-written because the system is symmetric positive
//! definite and this is all it needs; a sparse direct factorisation crate would
//! cost more to build than it saves here. Assembly runs in parallel over rows,
//! every row summing its elements in a fixed order, and every dot product
//! sums fixed-size chunks in order, so results do not depend on the thread count.

use super::split::cut_quad;
use super::untangle::cell_quality;
use super::FitOptions;
use crate::mesh::{Cell, CellKind, Point, VolumeMesh};
use crate::pipeline::{PipelineError, Progress};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

const POISSON: f64 = 0.3;
/// Redos allowed per step before the stiffness changes are accepted as they are.
const MAX_REDOS: usize = 6;
const CG_TOLERANCE: f64 = 1e-8;
const CG_MAX_ITERATIONS: usize = 5000;

/// What the relaxation did.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RelaxationStats {
    pub steps: usize,
    pub redone_steps: usize,
    pub unknowns: usize,
    pub cg_iterations: usize,
    pub max_cg_iterations: usize,
    /// Cells whose stiffness was raised at least once.
    pub stiffened_cells: usize,
    /// Cells at the stiffness cap.
    pub capped_cells: usize,
}

/// The tetrahedra of the mechanical model of one cell: coned from its
/// smallest node over the faces that do not contain it (conforming across
/// cells for the reason given in `split`).
fn model_tets(cell: &Cell, out: &mut Vec<[u32; 4]>) {
    let nodes = cell.nodes();
    if cell.kind == CellKind::Tetrahedron {
        out.push([nodes[0], nodes[1], nodes[2], nodes[3]]);
        return;
    }
    let apex = *nodes.iter().min().expect("nodes");
    for face in cell.kind.faces() {
        let ids: Vec<u32> = face.iter().map(|&l| nodes[l]).collect();
        if ids.contains(&apex) {
            continue;
        }
        let tris: Vec<[u32; 3]> = if ids.len() == 3 {
            vec![[ids[0], ids[1], ids[2]]]
        } else {
            cut_quad([ids[0], ids[1], ids[2], ids[3]]).to_vec()
        };
        for t in tris {
            out.push([t[0], t[2], t[1], apex]);
        }
    }
}

/// Shape-function gradients and |volume| of a linear tetrahedron.
fn tet_gradients(p: [Point; 4]) -> Option<([Vector3<f64>; 4], f64)> {
    let m = Matrix3::from_columns(&[p[1] - p[0], p[2] - p[0], p[3] - p[0]]);
    let det = m.determinant();
    if det.abs() <= f64::MIN_POSITIVE {
        return None;
    }
    let inv = m.try_inverse()?;
    // Rows of inv are the gradients of N1..N3; N0 = 1 − N1 − N2 − N3.
    let g1 = Vector3::new(inv[(0, 0)], inv[(0, 1)], inv[(0, 2)]);
    let g2 = Vector3::new(inv[(1, 0)], inv[(1, 1)], inv[(1, 2)]);
    let g3 = Vector3::new(inv[(2, 0)], inv[(2, 1)], inv[(2, 2)]);
    Some(([-(g1 + g2 + g3), g1, g2, g3], det.abs() / 6.0))
}

/// The 3 × 3 stiffness block coupling nodes i and j of an isotropic linear
/// tetrahedron: V (λ g_i g_jᵀ + μ g_j g_iᵀ + μ (g_i·g_j) I).
#[inline]
fn stiffness_block(gi: &Vector3<f64>, gj: &Vector3<f64>, volume: f64, young: f64) -> Matrix3<f64> {
    let lambda = young * POISSON / ((1.0 + POISSON) * (1.0 - 2.0 * POISSON));
    let mu = young / (2.0 * (1.0 + POISSON));
    (gi * gj.transpose() * lambda
        + gj * gi.transpose() * mu
        + Matrix3::identity() * (mu * gi.dot(gj)))
        * volume
}

/// A symmetric block-CSR matrix over the free nodes.
struct BlockCsr {
    offsets: Vec<usize>,
    columns: Vec<u32>,
    blocks: Vec<Matrix3<f64>>,
}

impl BlockCsr {
    fn multiply(&self, x: &[Vector3<f64>], y: &mut [Vector3<f64>]) {
        y.par_iter_mut().enumerate().for_each(|(r, out)| {
            let mut s = Vector3::zeros();
            for k in self.offsets[r]..self.offsets[r + 1] {
                s += self.blocks[k] * x[self.columns[k] as usize];
            }
            *out = s;
        });
    }
}

/// Σ a·b over fixed chunks summed in order: the same result on any thread count.
fn dot(a: &[Vector3<f64>], b: &[Vector3<f64>]) -> f64 {
    const CHUNK: usize = 2048;
    let partial: Vec<f64> = a
        .par_chunks(CHUNK)
        .zip(b.par_chunks(CHUNK))
        .map(|(x, y)| x.iter().zip(y).map(|(u, v)| u.dot(v)).sum())
        .collect();
    partial.iter().sum()
}

/// Preconditioned conjugate gradients; `x` holds the initial guess. Returns the iterations.
fn conjugate_gradients(
    a: &BlockCsr,
    preconditioner: &[Matrix3<f64>],
    b: &[Vector3<f64>],
    x: &mut [Vector3<f64>],
    progress: &Progress,
) -> Result<usize, PipelineError> {
    let n = b.len();
    let b_norm = dot(b, b).sqrt();
    if b_norm == 0.0 {
        x.iter_mut().for_each(|v| *v = Vector3::zeros());
        return Ok(0);
    }
    let mut r = vec![Vector3::zeros(); n];
    a.multiply(x, &mut r);
    r.par_iter_mut().zip(b).for_each(|(ri, bi)| *ri = bi - *ri);
    let mut z: Vec<Vector3<f64>> = r
        .par_iter()
        .zip(preconditioner)
        .map(|(ri, m)| m * ri)
        .collect();
    let mut p = z.clone();
    let mut rz = dot(&r, &z);
    let mut ap = vec![Vector3::zeros(); n];
    for iteration in 0..CG_MAX_ITERATIONS {
        if dot(&r, &r).sqrt() <= CG_TOLERANCE * b_norm {
            return Ok(iteration);
        }
        if iteration % 64 == 0 {
            progress.checkpoint()?;
        }
        a.multiply(&p, &mut ap);
        let pap = dot(&p, &ap);
        if pap <= 0.0 || !pap.is_finite() {
            return Err(PipelineError::Failed(format!(
                "relaxation: the stiffness matrix is not positive definite (pᵀAp = {pap:e} at iteration {iteration})"
            )));
        }
        let alpha = rz / pap;
        x.par_iter_mut()
            .zip(&p)
            .for_each(|(xi, pi)| *xi += pi * alpha);
        r.par_iter_mut()
            .zip(&ap)
            .for_each(|(ri, api)| *ri -= api * alpha);
        z.par_iter_mut()
            .zip(&r)
            .zip(preconditioner)
            .for_each(|((zi, ri), m)| *zi = m * ri);
        let rz_next = dot(&r, &z);
        let beta = rz_next / rz;
        rz = rz_next;
        p.par_iter_mut()
            .zip(&z)
            .for_each(|(pi, zi)| *pi = zi + *pi * beta);
    }
    Err(PipelineError::Failed(format!(
        "relaxation: conjugate gradients did not converge in {CG_MAX_ITERATIONS} iterations"
    )))
}

/// Runs algorithm 3: boundary nodes to `targets` in `options.max_steps`
/// steps, inner nodes (except `pinned`) relaxed.
pub fn relax(
    mesh: &mut VolumeMesh,
    targets: &[(u32, Point)],
    pinned: &[bool],
    options: &FitOptions,
    progress: &Progress,
) -> Result<RelaxationStats, PipelineError> {
    let n = mesh.points.len();
    let mut tets: Vec<[u32; 4]> = Vec::with_capacity(mesh.cells.len() * 6);
    let mut tet_cell: Vec<u32> = Vec::with_capacity(mesh.cells.len() * 6);
    for (c, cell) in mesh.cells.iter().enumerate() {
        let before = tets.len();
        model_tets(cell, &mut tets);
        tet_cell.extend(std::iter::repeat_n(c as u32, tets.len() - before));
    }
    // Node → model tetrahedra, in tetrahedron order.
    let mut node_tets: Vec<Vec<u32>> = vec![Vec::new(); n];
    for (t, tet) in tets.iter().enumerate() {
        for &v in tet {
            node_tets[v as usize].push(t as u32);
        }
    }
    let mut prescribed = vec![None; n];
    for &(v, target) in targets {
        prescribed[v as usize] =
            Some((target - mesh.points[v as usize]) / options.max_steps as f64);
    }
    for (v, &pin) in pinned.iter().enumerate() {
        if pin && prescribed[v].is_none() {
            prescribed[v] = Some(Vector3::zeros());
        }
    }
    let free: Vec<u32> = (0..n as u32)
        .filter(|&v| prescribed[v as usize].is_none() && !node_tets[v as usize].is_empty())
        .collect();
    let mut free_index = vec![u32::MAX; n];
    for (i, &v) in free.iter().enumerate() {
        free_index[v as usize] = i as u32;
    }
    // The sparsity pattern: each free node's free neighbours through a tetrahedron, sorted.
    let columns_of: Vec<Vec<u32>> = free
        .par_iter()
        .map(|&v| {
            let mut cols: Vec<u32> = node_tets[v as usize]
                .iter()
                .flat_map(|&t| tets[t as usize].iter().copied())
                .filter_map(|w| {
                    (free_index[w as usize] != u32::MAX).then_some(free_index[w as usize])
                })
                .collect();
            cols.sort_unstable();
            cols.dedup();
            cols
        })
        .collect();
    let mut offsets = vec![0usize; free.len() + 1];
    for (i, c) in columns_of.iter().enumerate() {
        offsets[i + 1] = offsets[i] + c.len();
    }
    let columns: Vec<u32> = columns_of.into_iter().flatten().collect();

    let mut young = vec![1.0f64; mesh.cells.len()];
    let mut stats = RelaxationStats {
        unknowns: 3 * free.len(),
        ..RelaxationStats::default()
    };
    let mut guess = vec![Vector3::zeros(); free.len()];
    for step in 0..options.max_steps {
        let start = mesh.points.clone();
        let quality_start: Vec<f64> = mesh
            .cells
            .par_iter()
            .map(|c| cell_quality(c.kind, mesh.cell_points(c).points(), options))
            .collect();
        let mut redos = 0;
        loop {
            progress.report("fit", 0.2 + 0.4 * (step as f64 / options.max_steps as f64))?;
            let points = &start;
            let element = |t: u32| -> Option<([Vector3<f64>; 4], f64)> {
                let tet = tets[t as usize];
                tet_gradients(tet.map(|v| points[v as usize]))
            };
            // Assemble the free rows and the right-hand side −K_fb Δu_b.
            let rows: Vec<(Vec<Matrix3<f64>>, Vector3<f64>)> = free
                .par_iter()
                .enumerate()
                .map(|(i, &v)| {
                    let cols = &columns[offsets[i]..offsets[i + 1]];
                    let mut blocks = vec![Matrix3::zeros(); cols.len()];
                    let mut rhs = Vector3::zeros();
                    for &t in &node_tets[v as usize] {
                        let Some((g, volume)) = element(t) else {
                            continue;
                        };
                        let tet = tets[t as usize];
                        let li = tet.iter().position(|&w| w == v).expect("node of its tet");
                        let e = young[tet_cell[t as usize] as usize];
                        for (lj, &w) in tet.iter().enumerate() {
                            let k = stiffness_block(&g[li], &g[lj], volume, e);
                            match prescribed[w as usize] {
                                Some(d) => rhs -= k * d,
                                None => {
                                    let j = free_index[w as usize];
                                    let slot =
                                        cols.binary_search(&j).expect("pattern holds the column");
                                    blocks[slot] += k;
                                }
                            }
                        }
                    }
                    (blocks, rhs)
                })
                .collect();
            let mut rhs = Vec::with_capacity(free.len());
            let mut blocks = Vec::with_capacity(columns.len());
            for (b, r) in rows {
                blocks.extend(b);
                rhs.push(r);
            }
            let matrix = BlockCsr {
                offsets: offsets.clone(),
                columns: columns.clone(),
                blocks,
            };
            let preconditioner: Vec<Matrix3<f64>> = (0..free.len())
                .into_par_iter()
                .map(|i| {
                    let cols = &matrix.columns[matrix.offsets[i]..matrix.offsets[i + 1]];
                    let slot = cols.binary_search(&(i as u32)).expect("diagonal block");
                    matrix.blocks[matrix.offsets[i] + slot]
                        .try_inverse()
                        .unwrap_or_else(Matrix3::identity)
                })
                .collect();
            let mut solution = guess.clone();
            let iterations =
                conjugate_gradients(&matrix, &preconditioner, &rhs, &mut solution, progress)?;
            stats.cg_iterations += iterations;
            stats.max_cg_iterations = stats.max_cg_iterations.max(iterations);
            mesh.points.clone_from(&start);
            for (v, d) in prescribed.iter().enumerate() {
                if let Some(d) = d {
                    mesh.points[v] += d;
                }
            }
            for (i, &v) in free.iter().enumerate() {
                mesh.points[v as usize] += solution[i];
            }
            guess = solution;
            // Stiffen the cells that are poor and got worse in this step.
            let quality: Vec<f64> = mesh
                .cells
                .par_iter()
                .map(|c| cell_quality(c.kind, mesh.cell_points(c).points(), options))
                .collect();
            let mut changed = false;
            for c in 0..mesh.cells.len() {
                if quality[c] < options.min_scaled_jacobian
                    && quality[c] < quality_start[c]
                    && young[c] < options.max_stiffness_factor
                {
                    young[c] = (young[c] * 2.0).min(options.max_stiffness_factor);
                    changed = true;
                }
            }
            if !changed || redos >= MAX_REDOS {
                break;
            }
            redos += 1;
            stats.redone_steps += 1;
        }
        stats.steps += 1;
    }
    // The boundary ends exactly on its targets, free of the steps' rounding.
    for &(v, target) in targets {
        mesh.points[v as usize] = target;
    }
    stats.stiffened_cells = young.iter().filter(|&&y| y > 1.0).count();
    stats.capped_cells = young
        .iter()
        .filter(|&&y| y >= options.max_stiffness_factor)
        .count();
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::testing::lattice_block;

    #[test]
    fn uniform_compression_of_a_block_is_linear_inside() {
        // A 4×4×4 block whose boundary is scaled by 0.9 about its centre: the
        // exact elastic solution is the same affine map, so every inner node
        // must land at 0.9 × its position (up to the solver tolerance).
        let mut mesh = lattice_block(4, 4, 4);
        mesh.mark_boundary();
        let centre = Point::new(2.0, 2.0, 2.0);
        let scaled = |p: &Point| centre + (p - centre) * 0.9;
        let targets: Vec<(u32, Point)> = mesh
            .boundary_nodes
            .iter()
            .map(|&v| (v, scaled(&mesh.points[v as usize])))
            .collect();
        let before = mesh.points.clone();
        let pinned = vec![false; mesh.points.len()];
        let options = FitOptions {
            max_steps: 3,
            ..FitOptions::default()
        };
        let stats = relax(&mut mesh, &targets, &pinned, &options, &Progress::silent()).unwrap();
        assert_eq!(stats.steps, 3);
        assert_eq!(stats.unknowns, 3 * 27);
        for (p, q) in before.iter().zip(&mesh.points) {
            assert!((scaled(p) - q).norm() < 1e-6, "{p} went to {q}");
        }
    }

    #[test]
    fn dot_products_do_not_depend_on_the_thread_count() {
        let v: Vec<Vector3<f64>> = (0..10_000)
            .map(|i| Vector3::new((i as f64).sin(), 1.0 / (1.0 + i as f64), (i % 7) as f64))
            .collect();
        let many = dot(&v, &v);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let one = pool.install(|| dot(&v, &v));
        assert_eq!(many.to_bits(), one.to_bits());
    }
}
