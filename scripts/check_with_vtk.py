#!/usr/bin/env python3
"""Checks files roimesh's writers produced the way a user would: opens each
with VTK (VTU, legacy VTK) or meshio (Gmsh MSH, Abaqus INP; meshio converts
cells to VTK's node order) and computes every cell's volume with
vtkCellSizeFilter. A valid cell must have positive volume.

    cargo run --release --example write_samples -- /tmp/roimesh_samples
    pip install vtk meshio
    python3 scripts/check_with_vtk.py /tmp/roimesh_samples
"""
import glob
import os
import sys

import vtk
from vtk.util.numpy_support import vtk_to_numpy

MESHIO_TO_VTK = {"tetra": vtk.VTK_TETRA, "pyramid": vtk.VTK_PYRAMID, "wedge": vtk.VTK_WEDGE,
                 "hexahedron": vtk.VTK_HEXAHEDRON}


def load(path):
    ext = os.path.splitext(path)[1]
    if ext == ".vtu":
        r = vtk.vtkXMLUnstructuredGridReader()
    elif ext == ".vtk":
        r = vtk.vtkUnstructuredGridReader()
    else:
        import meshio
        # meshio's Abaqus table lacks the 5-node pyramid C3D5 (same node order as VTK's pyramid).
        meshio.abaqus._abaqus.abaqus_to_meshio_type.setdefault("C3D5", "pyramid")
        m = meshio.read(path)
        g = vtk.vtkUnstructuredGrid()
        pts = vtk.vtkPoints()
        for p in m.points:
            pts.InsertNextPoint(*p)
        g.SetPoints(pts)
        for block in m.cells:
            t = MESHIO_TO_VTK.get(block.type)
            if t is None:
                continue  # boundary faces, vertices
            for ids in block.data:
                idl = vtk.vtkIdList()
                for i in ids:
                    idl.InsertNextId(int(i))
                g.InsertNextCell(t, idl)
        return g, sorted(m.cell_sets.keys()) + sorted(m.point_sets.keys())
    r.SetFileName(path)
    r.Update()
    g = r.GetOutput()
    names = [g.GetCellData().GetArrayName(i) for i in range(g.GetCellData().GetNumberOfArrays())]
    names += [g.GetPointData().GetArrayName(i) for i in range(g.GetPointData().GetNumberOfArrays())]
    return g, names


def main(folder):
    failures = 0
    for path in sorted(glob.glob(os.path.join(folder, "*"))):
        grid, names = load(path)
        f = vtk.vtkCellSizeFilter()
        f.SetInputData(grid)
        f.ComputeVertexCountOff()
        f.ComputeLengthOff()
        f.ComputeAreaOff()
        f.ComputeVolumeOn()
        f.Update()
        vol = vtk_to_numpy(f.GetOutput().GetCellData().GetArray("Volume"))
        types = [grid.GetCellType(i) for i in range(grid.GetNumberOfCells())]
        three_d = [v for v, t in zip(vol, types) if t in MESHIO_TO_VTK.values()]
        bad = sum(1 for v in three_d if not v > 0)
        failures += bad
        by_type = {}
        for t in types:
            by_type[t] = by_type.get(t, 0) + 1
        print(f"{os.path.basename(path):24s} cells={grid.GetNumberOfCells():4d} types={by_type} "
              f"min_volume={min(three_d):.6g} total_volume={sum(three_d):.6g} non_positive={bad} data={names}")
    print("OK: every cell has positive volume" if failures == 0 else f"FAIL: {failures} cells with volume <= 0")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "roimesh_samples"))
