//! Damped projection (thesis 5.2.2): the boundary nodes move to their
//! projections and the inner nodes next to them follow 50% of that
//! displacement, their neighbours 50% of that, and so on for a few rings: an
//! artificial compression that spares the projected cells from becoming slivers.

use super::topology::node_neighbours;
use super::FitOptions;
use crate::mesh::{Point, VolumeMesh};
use nalgebra::Vector3;

/// Moves the boundary nodes to `targets` and ring k of inner nodes by
/// `damping` times the mean displacement of their neighbours in ring k − 1
/// (the thesis sums the vectors; the mean keeps a node with many projected
/// neighbours from overshooting). `pinned` nodes do not follow.
pub fn damped_projection(
    mesh: &mut VolumeMesh,
    targets: &[(u32, Point)],
    pinned: &[bool],
    options: &FitOptions,
) {
    let neighbours = node_neighbours(mesh);
    let n = mesh.points.len();
    let mut displacement = vec![Vector3::zeros(); n];
    // ring[v]: 0 for boundary nodes, k for the k-th ring, usize::MAX beyond.
    let mut ring = vec![usize::MAX; n];
    let mut front: Vec<u32> = Vec::with_capacity(targets.len());
    for &(node, target) in targets {
        displacement[node as usize] = target - mesh.points[node as usize];
        ring[node as usize] = 0;
        front.push(node);
    }
    for k in 1..=options.damping_rings {
        let mut next: Vec<u32> = front
            .iter()
            .flat_map(|&v| neighbours[v as usize].iter().copied())
            .filter(|&w| ring[w as usize] == usize::MAX && !pinned[w as usize])
            .collect();
        next.sort_unstable();
        next.dedup();
        let moves: Vec<Vector3<f64>> = next
            .iter()
            .map(|&w| {
                let outer: Vec<&Vector3<f64>> = neighbours[w as usize]
                    .iter()
                    .filter(|&&v| ring[v as usize] == k - 1)
                    .map(|&v| &displacement[v as usize])
                    .collect();
                let sum = outer.iter().fold(Vector3::zeros(), |s, d| s + *d);
                sum * (options.damping / outer.len() as f64)
            })
            .collect();
        for (&w, d) in next.iter().zip(moves) {
            displacement[w as usize] = d;
            ring[w as usize] = k;
        }
        if next.is_empty() {
            break;
        }
        front = next;
    }
    for (p, d) in mesh.points.iter_mut().zip(&displacement) {
        *p += d;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::lattice_block;

    #[test]
    fn rings_follow_half_of_the_ring_outside() {
        // A 1 × 1 × 6 column whose top face is pushed down by 1: the nodes one
        // layer below follow 0.5, then 0.25, 0.125, and the rest stay.
        let mut mesh = lattice_block(1, 1, 6);
        let top: Vec<(u32, Point)> = (0..mesh.points.len() as u32)
            .filter(|&i| mesh.points[i as usize].z == 6.0)
            .map(|i| (i, mesh.points[i as usize] - Vector3::z()))
            .collect();
        let before = mesh.points.clone();
        let pinned = vec![false; mesh.points.len()];
        damped_projection(&mut mesh, &top, &pinned, &FitOptions::default());
        for (p, q) in before.iter().zip(&mesh.points) {
            let expected = match p.z as i32 {
                6 => 1.0,
                5 => 0.5,
                4 => 0.25,
                3 => 0.125,
                _ => 0.0,
            };
            assert!((p.z - q.z - expected).abs() < 1e-12, "z = {}", p.z);
        }
    }
}
