#!/usr/bin/env python3
"""Generate the VTK quality fixtures in tests/data/vtk_quality/.

For each cell type (and one mixed mesh) this builds a small unstructured grid with VTK:
ideal cells, randomly perturbed ones, inverted ones (mirrored, or one node pushed
through its neighbours' plane) and ones with warped quadrilateral faces. It writes the
grid with vtkXMLUnstructuredGridWriter at its default settings (appended, zlib) to
<name>.vtu, reads that file back, and evaluates the read grid with vtkMeshQuality
(scaled Jacobian for every type, aspect gamma for tetrahedra) and vtkCellSizeFilter
(volume). <name>.json beside it holds the exact points and cells of the read grid (float32
coordinates as VTK stores them by default, widened exactly to double) and VTK's numbers:
per cell, and per type the count, the minimum scaled Jacobian and the number of inverted
cells by both notions (volume <= 0, scaled Jacobian <= 0).

The project's tests (tests/vtk_quality.rs) read the JSON and compare our measures with
VTK's. Run from the repository root:  python3 scripts/vtk_quality_fixtures.py
Requires `pip install vtk numpy`. The output is deterministic (fixed seeds).
"""

import json
import math
import os
import sys

import numpy as np
import vtk
from vtk.util.numpy_support import vtk_to_numpy

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "data", "vtk_quality")

HEX, WEDGE, PYRAMID, TETRA = vtk.VTK_HEXAHEDRON, vtk.VTK_WEDGE, vtk.VTK_PYRAMID, vtk.VTK_TETRA
NAMES = {HEX: "hexahedron", WEDGE: "prism", PYRAMID: "pyramid", TETRA: "tetrahedron"}

S3 = math.sqrt(3.0) / 2.0
REFERENCE = {
    HEX: [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)],
    WEDGE: [(0, 0, 0), (1, 0, 0), (0.5, S3, 0), (0, 0, 1), (1, 0, 1), (0.5, S3, 1)],
    PYRAMID: [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0.5, 0.5, math.sqrt(0.5))],
    TETRA: [(0, 0, 0), (1, 0, 0), (0.5, S3, 0), (0.5, S3 / 3, math.sqrt(2.0 / 3.0))],
}
# Half a cube cut along a face diagonal: the prism an octree template produces.
OCTREE_PRISM = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (0, 1, 1)]
# The pyramid an octree template produces: a cube face and the cube's centre.
OCTREE_PYRAMID = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0.5, 0.5, 0.5)]
# For "pushed through": a corner and the point beyond its neighbours' plane to move it to.
QUAD_FACES = {
    HEX: [(0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)],
    WEDGE: [(0, 1, 4, 3), (1, 2, 5, 4), (2, 0, 3, 5)],
    PYRAMID: [(0, 1, 2, 3)],
    TETRA: [],
}
NEIGHBOURS = {
    HEX: {0: (1, 3, 4), 6: (5, 7, 2)},
    WEDGE: {0: (1, 2, 3), 4: (3, 5, 1)},
    PYRAMID: {0: (1, 3, 4), 4: (0, 1, 2, 3)},
    TETRA: {3: (0, 1, 2), 0: (1, 2, 3)},
}


def transform(points, rng, scale_range=(0.5, 3.0)):
    """A random rotation, scale and translation: quality measures must not notice."""
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    s = rng.uniform(*scale_range)
    t = rng.uniform(-10, 10, size=3)
    return np.asarray(points, float) @ q.T * s + t


def cells_of_type(ctype, rng):
    """(label, points) for one cell type: ideal, perturbed, inverted, warped."""
    out = []
    ref = np.asarray(REFERENCE[ctype], float)
    out.append(("ideal", ref.copy()))
    out.append(("ideal moved", transform(ref, rng)))
    if ctype == WEDGE:
        out.append(("octree prism", transform(OCTREE_PRISM, rng)))
    if ctype == PYRAMID:
        out.append(("octree pyramid", transform(OCTREE_PYRAMID, rng)))
        for h in (0.25, 0.5, 1.0, 2.0):
            p = ref.copy()
            p[4, 2] = h
            out.append((f"apex height {h}", p))
    for amplitude in (0.05, 0.15, 0.3):
        for _ in range(8):
            p = ref + rng.uniform(-amplitude, amplitude, size=ref.shape)
            out.append((f"perturbed {amplitude}", transform(p, rng)))
    # Inverted: mirrored (every corner negative) ...
    for _ in range(3):
        p = ref + rng.uniform(-0.1, 0.1, size=ref.shape)
        p[:, 2] = -p[:, 2]
        out.append(("mirrored", transform(p, rng)))
    # ... and one node pushed through the plane of its neighbours (locally inverted).
    for corner, neighbours in NEIGHBOURS[ctype].items():
        centre = ref[list(neighbours)].mean(axis=0)
        for depth in (0.3, 1.2):
            p = ref.copy()
            p[corner] = centre + depth * (centre - ref[corner])
            out.append((f"corner {corner} pushed through ({depth})", transform(p, rng)))
    # Warped quadrilateral faces: one node lifted along the face normal.
    for face in QUAD_FACES[ctype][:3]:
        a, b, c, d = (ref[i] for i in face)
        normal = np.cross(c - a, d - b)
        normal /= np.linalg.norm(normal)
        for lift in (0.2, 0.45):
            p = ref.copy()
            p[face[0]] += lift * normal
            out.append((f"face {face} warped {lift}", transform(p, rng)))
    return out


def build_grid(cells):
    grid = vtk.vtkUnstructuredGrid()
    points = vtk.vtkPoints()
    points.SetDataTypeToFloat()  # VTK's and ParaView's default
    for ctype, _label, pts in cells:
        ids = vtk.vtkIdList()
        for q in pts:
            ids.InsertNextId(points.InsertNextPoint(*q))
        grid.InsertNextCell(ctype, ids)
    grid.SetPoints(points)
    return grid


def write_and_read(grid, path):
    writer = vtk.vtkXMLUnstructuredGridWriter()
    writer.SetFileName(path)
    writer.SetInputData(grid)
    if writer.Write() != 1:
        sys.exit(f"could not write {path}")
    reader = vtk.vtkXMLUnstructuredGridReader()
    reader.SetFileName(path)
    reader.Update()
    return reader.GetOutput()


def quality(grid, tet_measure="scaled_jacobian"):
    q = vtk.vtkMeshQuality()
    q.SetInputData(grid)
    q.SetHexQualityMeasureToScaledJacobian()
    q.SetWedgeQualityMeasureToScaledJacobian()
    q.SetPyramidQualityMeasureToScaledJacobian()
    if tet_measure == "scaled_jacobian":
        q.SetTetQualityMeasureToScaledJacobian()
    else:
        q.SetTetQualityMeasureToAspectGamma()
    q.Update()
    return vtk_to_numpy(q.GetOutput().GetCellData().GetArray("Quality")).astype(float)


def volumes(grid):
    f = vtk.vtkCellSizeFilter()
    f.SetInputData(grid)
    f.ComputeVertexCountOff()
    f.ComputeLengthOff()
    f.ComputeAreaOff()
    f.ComputeVolumeOn()
    f.Update()
    return vtk_to_numpy(f.GetOutput().GetCellData().GetArray("Volume")).astype(float)


def fixture(name, cells):
    path = os.path.join(OUT, name + ".vtu")
    grid = write_and_read(build_grid(cells), path)
    sj = quality(grid)
    gamma = quality(grid, "aspect_gamma")
    vol = volumes(grid)
    points = vtk_to_numpy(grid.GetPoints().GetData()).astype(float)
    types = [grid.GetCellType(i) for i in range(grid.GetNumberOfCells())]
    connectivity = []
    for i in range(grid.GetNumberOfCells()):
        ids = grid.GetCell(i).GetPointIds()
        connectivity.append([ids.GetId(k) for k in range(ids.GetNumberOfIds())])
    summary = {}
    for ctype in sorted(set(types)):
        mask = np.array([t == ctype for t in types])
        summary[NAMES[ctype]] = {
            "count": int(mask.sum()),
            "min_scaled_jacobian": float(sj[mask].min()),
            "inverted_by_volume": int((vol[mask] <= 0).sum()),
            "inverted_by_scaled_jacobian": int((sj[mask] <= 0).sum()),
        }
    data = {
        "generator": "scripts/vtk_quality_fixtures.py",
        "vtk_version": vtk.vtkVersion.GetVTKVersion(),
        "vtu": name + ".vtu",
        "points": points.tolist(),
        "cells": [
            {"vtk_type": int(t), "nodes": c, "label": label}
            for t, c, (_, label, _) in zip(types, connectivity, cells)
        ],
        "scaled_jacobian": sj.tolist(),
        "volume": vol.tolist(),
        # vtkMeshQuality's tetrahedron aspect gamma (Verdict's tet_aspect_gamma), null for
        # other types: the ARC of thesis 3.3.6 for positive volume.
        "tet_aspect_gamma": [float(g) if t == TETRA else None for t, g in zip(types, gamma)],
        "summary": summary,
    }
    with open(os.path.join(OUT, name + ".json"), "w") as f:
        json.dump(data, f, indent=1)
        f.write("\n")
    print(name, {k: (v["count"], v["inverted_by_volume"], v["inverted_by_scaled_jacobian"]) for k, v in summary.items()})


def main():
    os.makedirs(OUT, exist_ok=True)
    mixed = []
    for seed, ctype in enumerate((HEX, WEDGE, PYRAMID, TETRA)):
        rng = np.random.default_rng(100 + seed)
        cells = [(ctype, label, pts) for label, pts in cells_of_type(ctype, rng)]
        fixture(NAMES[ctype], cells)
        mixed.extend(cells[::3])
    fixture("mixed", mixed)


if __name__ == "__main__":
    main()
