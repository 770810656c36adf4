#!/usr/bin/env python3
"""Reads the meshes roimesh wrote with the reference tools and prints what
they see as one JSON object (tests/reference_readers.rs asserts on it):

- VTK 9 (`vtk` on PyPI): the VTU and the legacy VTK, their cell types,
  `roi_id` values, the legacy title (units, version), vtkMeshQuality's
  scaled Jacobian per cell beside the file's `scaled_jacobian` array, and a
  repaired mesh's `displacement` point vectors;
- Gmsh's Python API (`gmsh`): the MSH's physical groups and their elements;
- meshio (`meshio`): every format it reads (VTU, VTK, MSH, INP), cell counts.

    python3 scripts/read_back.py DIR    # DIR holds mesh.vtu, mesh.vtk, mesh.msh, mesh.inp

Exit 3 when a tool is missing (the test skips, or fails under CI).
"""
import json
import os
import sys

try:
    import gmsh
    import meshio
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy
except ImportError as e:  # pragma: no cover - reported to the test
    print(f"missing reference tool: {e}", file=sys.stderr)
    sys.exit(3)

VTK_NAMES = {10: "tetrahedron", 12: "hexahedron", 13: "prism", 14: "pyramid"}


def read_vtk(path, xml):
    reader = vtk.vtkXMLUnstructuredGridReader() if xml else vtk.vtkUnstructuredGridReader()
    reader.SetFileName(path)
    if not xml:
        reader.ReadAllScalarsOn()
        reader.ReadAllFieldsOn()
    reader.Update()
    grid = reader.GetOutput()
    types = {}
    for i in range(grid.GetNumberOfCells()):
        name = VTK_NAMES.get(grid.GetCellType(i), str(grid.GetCellType(i)))
        types[name] = types.get(name, 0) + 1
    cell_data = grid.GetCellData()
    roi = cell_data.GetArray("roi_id")
    out = {
        "points": grid.GetNumberOfPoints(),
        "cells": grid.GetNumberOfCells(),
        "types": types,
        "roi_ids": sorted({int(v) for v in vtk_to_numpy(roi)}) if roi is not None else None,
        "cell_arrays": sorted(cell_data.GetArrayName(k) for k in range(cell_data.GetNumberOfArrays())),
        "point_arrays": sorted(grid.GetPointData().GetArrayName(k)
                               for k in range(grid.GetPointData().GetNumberOfArrays())),
    }
    if not xml:
        out["title"] = reader.GetHeader()
    quality = vtk.vtkMeshQuality()
    quality.SetInputData(grid)
    quality.SetTetQualityMeasureToScaledJacobian()
    quality.SetPyramidQualityMeasureToScaledJacobian()
    quality.SetWedgeQualityMeasureToScaledJacobian()
    quality.SetHexQualityMeasureToScaledJacobian()
    quality.Update()
    theirs = vtk_to_numpy(quality.GetOutput().GetCellData().GetArray("Quality")).astype(float)
    ours = cell_data.GetArray("scaled_jacobian")
    if ours is not None:
        ours = vtk_to_numpy(ours).astype(float)
        out["scaled_jacobian_max_difference"] = float(abs(ours - theirs).max())
        out["scaled_jacobian_min"] = float(theirs.min())
    displacement = grid.GetPointData().GetArray("displacement")
    if displacement is not None:
        d = vtk_to_numpy(displacement)
        out["displacement_components"] = displacement.GetNumberOfComponents()
        out["displacement_max"] = float((d ** 2).sum(axis=1).max() ** 0.5)
    return out


def read_gmsh(path):
    gmsh.initialize(["-noenv"])
    gmsh.option.setNumber("General.Terminal", 0)
    try:
        gmsh.open(path)
        groups = {}
        for dim, tag in gmsh.model.getPhysicalGroups():
            name = gmsh.model.getPhysicalName(dim, tag)
            elements = 0
            for entity in gmsh.model.getEntitiesForPhysicalGroup(dim, tag):
                _, tags, _ = gmsh.model.mesh.getElements(dim, entity)
                elements += sum(len(t) for t in tags)
            groups[name] = {"dim": dim, "elements": elements}
        types, tags, _ = gmsh.model.mesh.getElements(3)
        names = {4: "tetrahedron", 5: "hexahedron", 6: "prism", 7: "pyramid"}
        counts = {names.get(int(t), str(t)): len(ts) for t, ts in zip(types, tags)}
        views = [gmsh.view.getTags()]
        return {"groups": groups, "types": counts, "views": len(views[0])}
    finally:
        gmsh.finalize()


def read_meshio(path):
    mesh = meshio.read(path)
    counts = {}
    for block in mesh.cells:
        counts[block.type] = counts.get(block.type, 0) + len(block.data)
    return {"points": len(mesh.points), "types": counts}


def main(directory):
    result = {
        "vtk_version": vtk.vtkVersion.GetVTKVersion(),
        "gmsh_version": gmsh.__version__,
        "meshio_version": meshio.__version__,
        "vtu": read_vtk(os.path.join(directory, "mesh.vtu"), True),
        "vtk": read_vtk(os.path.join(directory, "mesh.vtk"), False),
        "msh": read_gmsh(os.path.join(directory, "mesh.msh")),
        "meshio": {},
    }
    for ext in ("vtu", "vtk", "msh", "inp"):
        try:
            result["meshio"][ext] = read_meshio(os.path.join(directory, f"mesh.{ext}"))
        except Exception as e:  # reported, the test decides
            result["meshio"][ext] = {"error": f"{type(e).__name__}: {e}"}
    repaired = os.path.join(directory, "repaired.vtu")
    if os.path.exists(repaired):
        result["repaired_vtu"] = read_vtk(repaired, True)
    print(json.dumps(result))


if __name__ == "__main__":
    main(sys.argv[1])
