//! Mechanical relaxation (thesis 3.3.7, algorithm 3, after Bucki et al.).
//!
//! The mesh is a linear elastic body of compressible material (Poisson ratio
//! 0.3, as the thesis chose so that it can be compressed). The boundary nodes
//! are driven to their projections in MAX_STEP equal steps; in each step the
//! inner nodes take the displacement that puts the body in equilibrium (an
//! incremental, updated-geometry linear solve). Cells whose quality falls
//! below the target and got worse in the step have their Young's modulus
//! doubled, up to a cap, and the step is redone from the same start, as
//! algorithm 3's do-while loop does (at most [`MAX_REDOS`] times a step).
//! The model is the band of inner nodes within
//! [`FitOptions::relaxation_rings`] rings of the boundary (the thesis'
//! whole mesh with 0): see [`relax`].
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

use super::measure::cell_quality;
use super::topology::cut_quad;
use super::FitOptions;
use crate::fit::FitError;
use crate::mesh::{Cell, CellKind, Point, VolumeMesh};
use crate::run::Progress;
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

const POISSON: f64 = 0.3;
/// Redos allowed per step before the stiffness changes are accepted as they
/// are. Algorithm 3 redoes a step until no stiffness changes, which on a mesh
/// of 10^5 cells does not happen before the cap (some cell always degrades a
/// little more): every step then cost seven solves. What more steps and
/// redos buy is fewer inverted cells for the quality stage; since that stage
/// splits the edges it cannot otherwise mend, its result no longer depends on
/// them: more steps and redos cost several times the time for the same
/// final quality (figures: docs/benchmarks.md, "Figures behind code comments").
const MAX_REDOS: usize = 1;
/// How much a degrading element's Young's modulus rises per redo ("for
/// example by a factor of two", 3.3.7).
const STIFFENING_FACTOR: f64 = 2.0;
/// The solve's relative residual. A step moves nodes by a fraction of a
/// cell, and the quality stage follows: 1e-3 leaves node errors of about
/// 1e-3 of that move in half the iterations of 1e-4, with as many inverted
/// cells after the relaxation as 1e-2 (figures: docs/benchmarks.md, "Figures behind code comments").
const CG_TOLERANCE: f64 = 1e-3;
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
        if face.iter().any(|&l| nodes[l] == apex) {
            continue;
        }
        let id = |k: usize| nodes[face[k]];
        let (tris, count) = if face.len() == 3 {
            ([[id(0), id(1), id(2)], [0; 3]], 1)
        } else {
            (cut_quad([id(0), id(1), id(2), id(3)]), 2)
        };
        for t in &tris[..count] {
            out.push([t[0], t[2], t[1], apex]);
        }
    }
}

/// Shape-function gradients and |volume| of a linear tetrahedron: with
/// edges a = p1 − p0, b = p2 − p0, c = p3 − p0 and det = a · (b × c), the
/// gradients of N1..N3 are the rows of the inverse of [a b c], (b × c) / det,
/// (c × a) / det and (a × b) / det, and N0 = 1 − N1 − N2 − N3.
fn tet_gradients(p: [Point; 4]) -> Option<([Vector3<f64>; 4], f64)> {
    let (a, b, c) = (p[1] - p[0], p[2] - p[0], p[3] - p[0]);
    let (bc, ca, ab) = (b.cross(&c), c.cross(&a), a.cross(&b));
    let det = a.dot(&bc);
    if det.abs() <= f64::MIN_POSITIVE || !det.is_finite() {
        return None;
    }
    let (g1, g2, g3) = (bc / det, ca / det, ab / det);
    Some(([-(g1 + g2 + g3), g1, g2, g3], det.abs() / 6.0))
}

/// The 3 × 3 stiffness block coupling nodes i and j of an isotropic linear
/// tetrahedron: V (λ g_i g_jᵀ + μ g_j g_iᵀ + μ (g_i·g_j) I).
#[inline]
fn stiffness_block(gi: &Vector3<f64>, gj: &Vector3<f64>, volume: f64, young: f64) -> Matrix3<f64> {
    let lambda = young * volume * LAMBDA_PER_YOUNG;
    let mu = young * volume * MU_PER_YOUNG;
    gi * gj.transpose() * lambda
        + gj * gi.transpose() * mu
        + Matrix3::identity() * (mu * gi.dot(gj))
}

/// The Lamé parameters per unit Young's modulus at [`POISSON`]: λ/E and μ/E.
const LAMBDA_PER_YOUNG: f64 = POISSON / ((1.0 + POISSON) * (1.0 - 2.0 * POISSON));
const MU_PER_YOUNG: f64 = 1.0 / (2.0 * (1.0 + POISSON));

/// Vectors are cut into chunks of this many nodes for the parallel passes;
/// every reduction sums its chunks' partial sums in chunk order, so results
/// do not depend on the thread count.
const CHUNK: usize = 1024;

/// A symmetric block-CSR matrix over the free nodes (the pattern borrowed:
/// it is the same for every step).
struct BlockCsr<'a> {
    offsets: &'a [usize],
    columns: &'a [u32],
    blocks: Vec<Matrix3<f64>>,
}

impl BlockCsr<'_> {
    /// `y = A x`, and `x · y` from the same pass.
    fn multiply_dot(&self, x: &[Vector3<f64>], y: &mut [Vector3<f64>]) -> f64 {
        let partial: Vec<f64> = y
            .par_chunks_mut(CHUNK)
            .enumerate()
            .map(|(k, out)| {
                let mut xy = 0.0;
                for (r, out) in (k * CHUNK..).zip(out.iter_mut()) {
                    let mut s = Vector3::zeros();
                    for b in self.offsets[r]..self.offsets[r + 1] {
                        s += self.blocks[b] * x[self.columns[b] as usize];
                    }
                    *out = s;
                    xy += s.dot(&x[r]);
                }
                xy
            })
            .collect();
        partial.iter().sum()
    }

    /// The inverse of row `i`'s diagonal block (the identity if it is singular).
    fn diagonal_inverse(&self, i: usize) -> Matrix3<f64> {
        let cols = &self.columns[self.offsets[i]..self.offsets[i + 1]];
        let slot = cols.binary_search(&(i as u32)).expect("diagonal block");
        self.blocks[self.offsets[i] + slot]
            .try_inverse()
            .unwrap_or_else(Matrix3::identity)
    }
}

/// Σ a·b over fixed chunks summed in order: the same result on any thread count.
fn dot(a: &[Vector3<f64>], b: &[Vector3<f64>]) -> f64 {
    let partial: Vec<f64> = a
        .par_chunks(CHUNK)
        .zip(b.par_chunks(CHUNK))
        .map(|(x, y)| x.iter().zip(y).map(|(u, v)| u.dot(v)).sum())
        .collect();
    partial.iter().sum()
}

/// Preconditioned conjugate gradients; `x` holds the initial guess. Returns
/// the iterations. Each iteration is three parallel passes (the product
/// with its dot product; the updates of x, r and z with theirs; the new
/// direction) instead of the textbook loop's eight; the product dominates
/// either way.
fn conjugate_gradients(
    a: &BlockCsr<'_>,
    preconditioner: &[Matrix3<f64>],
    b: &[Vector3<f64>],
    x: &mut [Vector3<f64>],
    progress: &Progress,
) -> Result<usize, FitError> {
    let n = b.len();
    let b_norm = dot(b, b).sqrt();
    if b_norm == 0.0 {
        x.iter_mut().for_each(|v| *v = Vector3::zeros());
        return Ok(0);
    }
    let mut r = vec![Vector3::zeros(); n];
    a.multiply_dot(x, &mut r);
    r.par_iter_mut().zip(b).for_each(|(ri, bi)| *ri = bi - *ri);
    let mut z: Vec<Vector3<f64>> = r
        .par_iter()
        .zip(preconditioner)
        .map(|(ri, m)| m * ri)
        .collect();
    let mut p = z.clone();
    let mut rz = dot(&r, &z);
    let mut rr = dot(&r, &r);
    let mut ap = vec![Vector3::zeros(); n];
    for iteration in 0..CG_MAX_ITERATIONS {
        if rr.sqrt() <= CG_TOLERANCE * b_norm {
            return Ok(iteration);
        }
        if iteration % 64 == 0 {
            progress.checkpoint()?;
        }
        let pap = a.multiply_dot(&p, &mut ap);
        if pap <= 0.0 || !pap.is_finite() {
            return Err(FitError::NotPositiveDefinite {
                curvature: pap,
                iteration,
            });
        }
        let alpha = rz / pap;
        let partial: Vec<(f64, f64)> = x
            .par_chunks_mut(CHUNK)
            .zip(r.par_chunks_mut(CHUNK))
            .zip(z.par_chunks_mut(CHUNK))
            .zip(p.par_chunks(CHUNK).zip(ap.par_chunks(CHUNK)))
            .zip(preconditioner.par_chunks(CHUNK))
            .map(|((((x, r), z), (p, ap)), m)| {
                let (mut rz, mut rr) = (0.0, 0.0);
                for k in 0..x.len() {
                    x[k] += p[k] * alpha;
                    r[k] -= ap[k] * alpha;
                    z[k] = m[k] * r[k];
                    rz += r[k].dot(&z[k]);
                    rr += r[k].norm_squared();
                }
                (rz, rr)
            })
            .collect();
        let rz_next: f64 = partial.iter().map(|&(rz, _)| rz).sum();
        rr = partial.iter().map(|&(_, rr)| rr).sum();
        let beta = rz_next / rz;
        rz = rz_next;
        p.par_iter_mut()
            .zip(&z)
            .for_each(|(pi, zi)| *pi = zi + *pi * beta);
    }
    Err(FitError::NotConverged {
        iterations: CG_MAX_ITERATIONS,
    })
}

/// A model tetrahedron's shape-function gradients and volume at a step's start.
type Element = Option<([Vector3<f64>; 4], f64)>;

/// A column that is not an unknown: its displacement goes to the right-hand side.
const PRESCRIBED: u32 = u32::MAX;

/// A tetrahedron of the system (one with a free node) as one free row sees
/// it: its index among the system's, the row node's place in it and, per
/// node of it, the place of that node's column among the row's blocks (or
/// [`PRESCRIBED`]). Found once, so that no assembly searches the pattern.
#[derive(Clone, Copy)]
struct RowTet {
    tet: u32,
    local: u8,
    slots: [u32; 4],
}

/// The mechanical model's connectivity: what assembling a row reads.
struct Model<'a> {
    /// The system's tetrahedra (those with a free node) and their cells.
    tets: &'a [[u32; 4]],
    tet_cell: &'a [u32],
    /// The tetrahedra of free row i: `row_tets[row_offsets[i]..row_offsets[i + 1]]`.
    row_offsets: &'a [usize],
    row_tets: &'a [RowTet],
    /// The displacement of a node in this step, if it is not an unknown.
    prescribed: &'a [Option<Vector3<f64>>],
}

/// A free row's blocks and right-hand side, to be assembled in parallel.
type RowBlocks<'a> = (usize, &'a mut [Matrix3<f64>], &'a mut Vector3<f64>);

/// Adds `modulus[cell]` times the stiffness of every model tetrahedron of
/// the cells with a non-zero modulus to the free rows of `matrix` that
/// `rows` selects (all if `None`), and the prescribed nodes' share to
/// `rhs`. Rows in parallel, each summing its tetrahedra in order: the same
/// result on any thread count. The first assembly of a step passes the
/// moduli, a redo their rise, since K is linear in them.
fn add_stiffness(
    model: &Model<'_>,
    elements: &[Element],
    modulus: &[f64],
    rows: Option<&[bool]>,
    matrix: &mut BlockCsr<'_>,
    rhs: &mut [Vector3<f64>],
) {
    let offsets = matrix.offsets;
    let mut row_blocks: Vec<RowBlocks<'_>> = Vec::with_capacity(rhs.len());
    let mut rest = &mut matrix.blocks[..];
    for (i, rhs) in rhs.iter_mut().enumerate() {
        let (row, tail) = rest.split_at_mut(offsets[i + 1] - offsets[i]);
        rest = tail;
        if rows.is_none_or(|rows| rows[i]) {
            row_blocks.push((i, row, rhs));
        }
    }
    row_blocks.into_par_iter().for_each(|(i, blocks, rhs)| {
        for row_tet in &model.row_tets[model.row_offsets[i]..model.row_offsets[i + 1]] {
            let t = row_tet.tet as usize;
            let e = modulus[model.tet_cell[t] as usize];
            if e == 0.0 {
                continue;
            }
            let Some((g, volume)) = &elements[t] else {
                continue;
            };
            let gi = &g[row_tet.local as usize];
            for (lj, &slot) in row_tet.slots.iter().enumerate() {
                let k = stiffness_block(gi, &g[lj], *volume, e);
                if slot == PRESCRIBED {
                    if let Some(d) = model.prescribed[model.tets[t][lj] as usize] {
                        *rhs -= k * d;
                    }
                } else {
                    blocks[slot as usize] += k;
                }
            }
        }
    });
}

/// Runs algorithm 3: boundary nodes to `targets` in `options.max_steps`
/// steps, the inner nodes of the model (except `pinned`) relaxed.
///
/// The model is the band of inner nodes within `options.relaxation_rings`
/// rings of the boundary (0: every inner node, the thesis' model); the nodes
/// beyond it hold still. A boundary displacement of up to half a cell, in
/// directions that change from node to node, fades within a few rings, and
/// with the band held on both sides the system is far better conditioned:
/// conjugate gradients need a few dozen iterations instead of hundreds.
///
/// Per step the elements' shape-function gradients are computed once at the
/// step's start; a redo changes only the stiffened cells' Young's moduli, so
/// the rows of their nodes are updated by their difference instead of the
/// matrix being assembled again, and the solve starts from the last solution.
pub fn relax(
    mesh: &mut VolumeMesh,
    targets: &[(u32, Point)],
    pinned: &[bool],
    options: &FitOptions,
    progress: &Progress,
) -> Result<RelaxationStats, FitError> {
    let clock = std::time::Instant::now();
    let n = mesh.points.len();
    let mut tets: Vec<[u32; 4]> = Vec::with_capacity(mesh.cells.len() * 6);
    let mut tet_cell: Vec<u32> = Vec::with_capacity(mesh.cells.len() * 6);
    // The model tetrahedra of cell c are tets[cell_tets[c]..cell_tets[c + 1]].
    let mut cell_tets: Vec<usize> = Vec::with_capacity(mesh.cells.len() + 1);
    for (c, cell) in mesh.cells.iter().enumerate() {
        cell_tets.push(tets.len());
        let before = tets.len();
        model_tets(cell, &mut tets);
        tet_cell.extend(std::iter::repeat_n(c as u32, tets.len() - before));
    }
    cell_tets.push(tets.len());
    // Node → model tetrahedra, in tetrahedron order (CSR).
    let mut node_offsets = vec![0usize; n + 1];
    for tet in &tets {
        for &v in tet {
            node_offsets[v as usize + 1] += 1;
        }
    }
    for v in 0..n {
        node_offsets[v + 1] += node_offsets[v];
    }
    let mut node_tets = vec![0u32; node_offsets[n]];
    let mut fill = node_offsets.clone();
    for (t, tet) in tets.iter().enumerate() {
        for &v in tet {
            node_tets[fill[v as usize]] = t as u32;
            fill[v as usize] += 1;
        }
    }
    let tets_of = |v: u32| &node_tets[node_offsets[v as usize]..node_offsets[v as usize + 1]];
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
    // The band: rings of nodes around the driven ones, through the model's edges.
    if options.relaxation_rings > 0 {
        let mut in_band = vec![false; n];
        let mut front: Vec<u32> = targets.iter().map(|&(v, _)| v).collect();
        for &v in &front {
            in_band[v as usize] = true;
        }
        for _ in 0..options.relaxation_rings {
            let mut next: Vec<u32> = Vec::with_capacity(front.len() * 2);
            for &v in &front {
                for &t in tets_of(v) {
                    for &w in &tets[t as usize] {
                        if !in_band[w as usize] {
                            in_band[w as usize] = true;
                            next.push(w);
                        }
                    }
                }
            }
            front = next;
        }
        for (v, p) in prescribed.iter_mut().enumerate() {
            if !in_band[v] && p.is_none() {
                *p = Some(Vector3::zeros());
            }
        }
    }
    let free: Vec<u32> = (0..n as u32)
        .filter(|&v| prescribed[v as usize].is_none() && !tets_of(v).is_empty())
        .collect();
    let mut free_index = vec![PRESCRIBED; n];
    for (i, &v) in free.iter().enumerate() {
        free_index[v as usize] = i as u32;
    }
    let moves = |v: u32| {
        free_index[v as usize] != PRESCRIBED
            || prescribed[v as usize].is_some_and(|d| d != Vector3::zeros())
    };
    // Only the tetrahedra with a free node enter the system, and only the
    // cells with a node that moves can change quality.
    let mut system_index = vec![PRESCRIBED; tets.len()];
    let mut system_tets: Vec<[u32; 4]> = Vec::new();
    let mut system_cell: Vec<u32> = Vec::new();
    for (t, tet) in tets.iter().enumerate() {
        if tet.iter().any(|&v| free_index[v as usize] != PRESCRIBED) {
            system_index[t] = system_tets.len() as u32;
            system_tets.push(*tet);
            system_cell.push(tet_cell[t]);
        }
    }
    let watched: Vec<u32> = (0..mesh.cells.len() as u32)
        .into_par_iter()
        .filter(|&c| mesh.cells[c as usize].nodes().iter().any(|&v| moves(v)))
        .collect();
    // The sparsity pattern: each free node's free neighbours through a
    // tetrahedron, sorted; and each row's tetrahedra with the slots of their
    // nodes' blocks in the row. A dense column → slot map per thread (reset
    // after each row) finds both in one pass without searching.
    let rows: Vec<(Vec<u32>, Vec<RowTet>)> = free
        .par_iter()
        .map_init(
            || vec![PRESCRIBED; free.len()],
            |slot_of, &v| {
                let mut cols: Vec<u32> = Vec::new();
                for &t in tets_of(v) {
                    for &w in &tets[t as usize] {
                        let j = free_index[w as usize];
                        if j != PRESCRIBED && slot_of[j as usize] == PRESCRIBED {
                            slot_of[j as usize] = 0;
                            cols.push(j);
                        }
                    }
                }
                cols.sort_unstable();
                for (k, &j) in cols.iter().enumerate() {
                    slot_of[j as usize] = k as u32;
                }
                let row_tets = tets_of(v)
                    .iter()
                    .map(|&t| {
                        let tet = tets[t as usize];
                        RowTet {
                            tet: system_index[t as usize],
                            local: tet.iter().position(|&w| w == v).expect("node of its tet") as u8,
                            slots: tet.map(|w| match free_index[w as usize] {
                                PRESCRIBED => PRESCRIBED,
                                j => slot_of[j as usize],
                            }),
                        }
                    })
                    .collect();
                for &j in &cols {
                    slot_of[j as usize] = PRESCRIBED;
                }
                (cols, row_tets)
            },
        )
        .collect();
    let mut offsets = vec![0usize; free.len() + 1];
    let mut row_offsets = vec![0usize; free.len() + 1];
    for (i, (cols, row_tets)) in rows.iter().enumerate() {
        offsets[i + 1] = offsets[i] + cols.len();
        row_offsets[i + 1] = row_offsets[i] + row_tets.len();
    }
    let mut columns: Vec<u32> = Vec::with_capacity(offsets[free.len()]);
    let mut row_tets: Vec<RowTet> = Vec::with_capacity(row_offsets[free.len()]);
    for (cols, tets_of_row) in rows {
        columns.extend(cols);
        row_tets.extend(tets_of_row);
    }
    let model = Model {
        tets: &system_tets,
        tet_cell: &system_cell,
        row_offsets: &row_offsets,
        row_tets: &row_tets,
        prescribed: &prescribed,
    };

    let setup_seconds = clock.elapsed().as_secs_f64();
    let (mut assembly_seconds, mut solve_seconds, mut quality_seconds) = (0.0, 0.0, 0.0);
    let mut young = vec![1.0f64; mesh.cells.len()];
    let mut stats = RelaxationStats {
        unknowns: 3 * free.len(),
        ..RelaxationStats::default()
    };
    let mut guess = vec![Vector3::zeros(); free.len()];
    let mut start = mesh.points.clone();
    let mut elements: Vec<Element> = vec![None; system_tets.len()];
    for step in 0..options.max_steps {
        progress.report("fit", 0.2 + 0.4 * (step as f64 / options.max_steps as f64))?;
        start.clone_from(&mesh.points);
        let lap = std::time::Instant::now();
        // The elements at the step's start: the same for every redo.
        elements
            .par_iter_mut()
            .zip(&system_tets)
            .for_each(|(element, tet)| *element = tet_gradients(tet.map(|v| start[v as usize])));
        // Assemble the free rows and the right-hand side −K_fb Δu_b.
        let mut matrix = BlockCsr {
            offsets: &offsets,
            columns: &columns,
            blocks: vec![Matrix3::zeros(); columns.len()],
        };
        let mut rhs = vec![Vector3::zeros(); free.len()];
        add_stiffness(&model, &elements, &young, None, &mut matrix, &mut rhs);
        let mut preconditioner: Vec<Matrix3<f64>> = (0..free.len())
            .into_par_iter()
            .map(|i| matrix.diagonal_inverse(i))
            .collect();
        assembly_seconds += lap.elapsed().as_secs_f64();
        let mut redos = 0;
        loop {
            let mut solution = guess.clone();
            let lap = std::time::Instant::now();
            let iterations =
                conjugate_gradients(&matrix, &preconditioner, &rhs, &mut solution, progress)?;
            solve_seconds += lap.elapsed().as_secs_f64();
            stats.cg_iterations += iterations;
            stats.max_cg_iterations = stats.max_cg_iterations.max(iterations);
            mesh.points
                .par_iter_mut()
                .zip(&start)
                .zip(&prescribed)
                .for_each(|((p, s), d)| *p = s + d.unwrap_or_else(Vector3::zeros));
            for (i, &v) in free.iter().enumerate() {
                mesh.points[v as usize] += solution[i];
            }
            guess = solution;
            if redos >= MAX_REDOS {
                break;
            }
            // Stiffen the cells that are poor and got worse in this step
            // (their quality at the step's start is needed only for the poor).
            let lap = std::time::Instant::now();
            let degraded: Vec<bool> = watched
                .par_iter()
                .map(|&c| {
                    let cell = &mesh.cells[c as usize];
                    let now = cell_quality(cell.kind, mesh.cell_points(cell).points(), options);
                    if now >= options.min_scaled_jacobian
                        || young[c as usize] >= options.max_stiffness_factor
                    {
                        return false;
                    }
                    let mut at_start = [Point::origin(); 8];
                    for (p, &v) in at_start.iter_mut().zip(cell.nodes()) {
                        *p = start[v as usize];
                    }
                    now < cell_quality(cell.kind, &at_start[..cell.nodes().len()], options)
                })
                .collect();
            let mut rise = vec![0.0f64; mesh.cells.len()];
            let mut rows = vec![false; free.len()];
            let mut stiffened = false;
            for (&c, _) in watched.iter().zip(&degraded).filter(|(_, &d)| d) {
                let y = young[c as usize];
                let raised = (y * STIFFENING_FACTOR).min(options.max_stiffness_factor);
                young[c as usize] = raised;
                rise[c as usize] = raised - y;
                stiffened = true;
                for tet in &tets[cell_tets[c as usize]..cell_tets[c as usize + 1]] {
                    for &v in tet {
                        if free_index[v as usize] != PRESCRIBED {
                            rows[free_index[v as usize] as usize] = true;
                        }
                    }
                }
            }
            quality_seconds += lap.elapsed().as_secs_f64();
            if !stiffened {
                break;
            }
            let lap = std::time::Instant::now();
            // K and the right-hand side are linear in the moduli: add the
            // stiffened cells' share times the rise of theirs to the rows
            // of their nodes.
            add_stiffness(&model, &elements, &rise, Some(&rows), &mut matrix, &mut rhs);
            let updated: Vec<(usize, Matrix3<f64>)> = (0..free.len())
                .into_par_iter()
                .filter(|&i| rows[i])
                .map(|i| (i, matrix.diagonal_inverse(i)))
                .collect();
            for (i, inverse) in updated {
                preconditioner[i] = inverse;
            }
            assembly_seconds += lap.elapsed().as_secs_f64();
            redos += 1;
            stats.redone_steps += 1;
        }
        stats.steps += 1;
    }
    // The boundary ends exactly on its targets, free of the steps' rounding.
    for &(v, target) in targets {
        mesh.points[v as usize] = target;
    }
    tracing::debug!(
        setup_seconds,
        assembly_seconds,
        solve_seconds,
        quality_seconds,
        total_seconds = clock.elapsed().as_secs_f64(),
        "fit: relaxation"
    );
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
    use crate::shapes::lattice_block;

    /// Scaling by 0.9 about the centre of an n×n×n block.
    fn shrunk(n: usize, p: &Point) -> Point {
        let half = n as f64 / 2.0;
        let centre = Point::new(half, half, half);
        centre + (p - centre) * 0.9
    }

    /// An n×n×n lattice block with its boundary nodes' targets [`shrunk`].
    fn compressed_block(n: usize) -> (VolumeMesh, Vec<(u32, Point)>) {
        let mut mesh = lattice_block(n, n, n);
        mesh.mark_boundary();
        let targets: Vec<(u32, Point)> = mesh
            .boundary_nodes
            .iter()
            .map(|&v| (v, shrunk(n, &mesh.points[v as usize])))
            .collect();
        (mesh, targets)
    }

    #[test]
    fn uniform_compression_of_a_block_is_linear_inside() {
        // A 4×4×4 block whose boundary is scaled by 0.9 about its centre: the
        // exact elastic solution is the same affine map, so every inner node
        // must land at 0.9 × its position (up to the solver tolerance).
        let (mut mesh, targets) = compressed_block(4);
        let before = mesh.points.clone();
        let scaled = |p: &Point| shrunk(4, p);
        let pinned = vec![false; mesh.points.len()];
        let options = FitOptions {
            max_steps: 3,
            ..FitOptions::default()
        };
        let stats = relax(&mut mesh, &targets, &pinned, &options, &Progress::silent()).unwrap();
        assert_eq!(stats.steps, 3);
        assert_eq!(stats.unknowns, 3 * 27);
        // Inner nodes move by 0.1–0.17; the solver's relative residual of
        // 1e-3 leaves them within 1.7e-4 of the exact position (measured).
        for (p, q) in before.iter().zip(&mesh.points) {
            assert!((scaled(p) - q).norm() < 3e-4, "{p} went to {q}");
        }
    }

    #[test]
    fn nodes_beyond_the_band_hold_still() {
        // An 8×8×8 block compressed as above with a band of one ring: the
        // nodes next to the boundary (a coordinate 1 or 7) move, the deeper
        // ones (every coordinate in 2..=6) do not; with the whole mesh as
        // the model (0 rings) they all take the affine map.
        for rings in [1, 0] {
            let (mut mesh, targets) = compressed_block(8);
            let before = mesh.points.clone();
            let scaled = |p: &Point| shrunk(8, p);
            let pinned = vec![false; mesh.points.len()];
            let options = FitOptions {
                relaxation_rings: rings,
                ..FitOptions::default()
            };
            let stats = relax(&mut mesh, &targets, &pinned, &options, &Progress::silent()).unwrap();
            let deep = |p: &Point| (0..3).all(|a| (2.0..=6.0).contains(&p[a]));
            let inner = |p: &Point| (0..3).all(|a| (1.0..=7.0).contains(&p[a]));
            if rings == 1 {
                assert_eq!(stats.unknowns, 3 * (7 * 7 * 7 - 5 * 5 * 5));
            } else {
                assert_eq!(stats.unknowns, 3 * 7 * 7 * 7);
            }
            for (p, q) in before.iter().zip(&mesh.points) {
                if rings == 0 {
                    // Moves up to 0.35: within 9.4e-4 at the relative residual 1e-3 (measured).
                    assert!((scaled(p) - q).norm() < 2e-3, "{p} went to {q}");
                } else if deep(p) {
                    assert_eq!(p, q, "a node beyond the band moved");
                } else if inner(p) {
                    // 3 or more from the centre: 0.3 or more under the affine map.
                    assert!((q - p).norm() > 0.05, "{p} did not follow the boundary");
                }
            }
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
