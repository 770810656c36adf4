#!/usr/bin/env python3
"""Writes tests/data/vtk/*: small mixed meshes written by VTK itself, in every
encoding its writers offer, plus one JSON per file with what VTK reads back
(exact points, cells in roimesh's terms, the region array when present).

The files are ours and small; `tests/vtk_fixtures.rs` reads each with our
readers and compares to the JSON. Run with the VTK Python package
(`pip install vtk`):  python3 scripts/make_vtk_fixtures.py
"""
import json
import os
import random
import struct

import vtk
from vtk.util.numpy_support import vtk_to_numpy

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "data", "vtk")

# VTK ids of the linear 3D cells roimesh keeps, and their names.
KINDS = {10: "tetrahedron", 12: "hexahedron", 13: "prism", 14: "pyramid"}


def mixed_grid(float32_points, with_region, with_lower_dim, with_voxel):
    """A conforming hexahedron + prism + pyramid + tetrahedron (as in
    roimesh's io::samples::mixed_mesh), points jittered so that every
    coordinate has a full mantissa, plus optional extra cells."""
    rng = random.Random(7)
    base = [
        (0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0),
        (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1),
        (2, 0, 0), (2, 1, 0), (0.5, 0.5, 1.6), (0.5, -0.6, 1.3),
    ]
    pts = vtk.vtkPoints()
    pts.SetDataTypeToFloat() if float32_points else pts.SetDataTypeToDouble()
    for p in base:
        pts.InsertNextPoint(*[c + rng.uniform(-0.01, 0.01) for c in p])
    cells = [
        (vtk.VTK_HEXAHEDRON, [0, 1, 2, 3, 4, 5, 6, 7]),
        (vtk.VTK_WEDGE, [1, 5, 8, 2, 6, 9]),
        (vtk.VTK_PYRAMID, [4, 5, 6, 7, 10]),
        (vtk.VTK_TETRA, [4, 5, 10, 11]),
    ]
    if with_lower_dim:
        cells.insert(1, (vtk.VTK_TRIANGLE, [0, 1, 2]))
        cells.append((vtk.VTK_VERTEX, [11]))
        cells.append((vtk.VTK_LINE, [0, 8]))
    if with_voxel:
        # A voxel beside the hexahedron (x in [-1, 0]): lattice order x fastest.
        first = pts.GetNumberOfPoints()
        for z in (0, 1):
            for y in (0, 1):
                for x in (-1, 0):
                    pts.InsertNextPoint(x - 0.001, y, z)
        cells.append((vtk.VTK_VOXEL, list(range(first, first + 8))))
    grid = vtk.vtkUnstructuredGrid()
    grid.SetPoints(pts)
    for t, ids in cells:
        idl = vtk.vtkIdList()
        for i in ids:
            idl.InsertNextId(i)
        grid.InsertNextCell(t, idl)
    if with_region:
        region = vtk.vtkIntArray()
        region.SetName("region")
        for k, (t, _) in enumerate(cells):
            region.InsertNextValue(1 if k % 2 == 0 else 0)
        grid.GetCellData().AddArray(region)
    temperature = vtk.vtkDoubleArray()
    temperature.SetName("temperature")
    temperature.SetNumberOfComponents(3)
    for k in range(len(cells)):
        temperature.InsertNextTuple3(k, 2.5 * k, -k)
    grid.GetCellData().AddArray(temperature)
    return grid


def expected(path, reader):
    """What VTK reads back, in roimesh's terms."""
    reader.SetFileName(path)
    reader.Update()
    g = reader.GetOutput()
    points = vtk_to_numpy(g.GetPoints().GetData()).astype(float).tolist()
    cells, region = [], []
    region_arr = g.GetCellData().GetArray("region")
    for c in range(g.GetNumberOfCells()):
        t = g.GetCellType(c)
        ids = [g.GetCell(c).GetPointId(k) for k in range(g.GetCell(c).GetNumberOfPoints())]
        if t == vtk.VTK_VOXEL:
            ids = [ids[i] for i in (0, 1, 3, 2, 4, 5, 7, 6)]
            kind = "hexahedron"
        elif t in KINDS:
            kind = KINDS[t]
        else:
            continue  # lower-dimensional: skipped by roimesh's readers
        cells.append({"kind": kind, "nodes": ids})
        if region_arr is not None:
            region.append(int(region_arr.GetValue(c)))
    return {
        "vtk_version": vtk.vtkVersion.GetVTKVersion(),
        "points": points,
        # The exact bits: JSON number parsers are not all correctly rounded.
        "points_bits": [[struct.unpack("<Q", struct.pack("<d", c))[0] for c in p] for p in points],
        "cells": cells,
        "region": region if region_arr is not None else None,
    }


def write_xml(name, grid, configure):
    w = vtk.vtkXMLUnstructuredGridWriter()
    path = os.path.join(OUT, name + ".vtu")
    w.SetFileName(path)
    w.SetInputData(grid)
    configure(w)
    assert w.Write() == 1, name
    return path, vtk.vtkXMLUnstructuredGridReader()


def write_legacy(name, grid, binary, version):
    w = vtk.vtkUnstructuredGridWriter()
    path = os.path.join(OUT, name + ".vtk")
    w.SetFileName(path)
    w.SetInputData(grid)
    w.SetFileTypeToBinary() if binary else w.SetFileTypeToASCII()
    if version is not None:
        w.SetFileVersion(version)
    assert w.Write() == 1, name
    return path, vtk.vtkUnstructuredGridReader()


def main():
    os.makedirs(OUT, exist_ok=True)
    plain = mixed_grid(False, True, False, False)
    paraview_like = mixed_grid(True, True, True, False)
    no_tags = mixed_grid(False, False, True, True)

    def ascii(w):
        w.SetDataModeToAscii()

    def binary_raw(w):
        w.SetDataModeToBinary()
        w.SetCompressorTypeToNone()

    def binary_zlib_u32(w):
        w.SetDataModeToBinary()
        w.SetCompressorTypeToZLib()
        w.SetHeaderTypeToUInt32()
        w.SetBlockSize(64)  # several compressed blocks per array

    def appended_raw(w):
        w.SetDataModeToAppended()
        w.EncodeAppendedDataOff()
        w.SetCompressorTypeToNone()

    def appended_base64(w):
        w.SetDataModeToAppended()
        w.EncodeAppendedDataOn()
        w.SetCompressorTypeToNone()

    def default(w):
        pass  # appended, raw, zlib: VTK's and ParaView's default

    def default_small_blocks(w):
        w.SetBlockSize(96)

    jobs = [
        ("xml_ascii", lambda: write_xml("xml_ascii", plain, ascii)),
        ("xml_binary", lambda: write_xml("xml_binary", plain, binary_raw)),
        ("xml_binary_zlib_uint32", lambda: write_xml("xml_binary_zlib_uint32", plain, binary_zlib_u32)),
        ("xml_appended_raw", lambda: write_xml("xml_appended_raw", plain, appended_raw)),
        ("xml_appended_base64", lambda: write_xml("xml_appended_base64", plain, appended_base64)),
        ("xml_default_zlib", lambda: write_xml("xml_default_zlib", plain, default)),
        ("xml_paraview_float32", lambda: write_xml("xml_paraview_float32", paraview_like, default_small_blocks)),
        ("xml_no_tags_voxel", lambda: write_xml("xml_no_tags_voxel", no_tags, default)),
        ("legacy_ascii", lambda: write_legacy("legacy_ascii", plain, False, None)),
        ("legacy_binary", lambda: write_legacy("legacy_binary", paraview_like, True, None)),
        ("legacy_ascii_v42", lambda: write_legacy("legacy_ascii_v42", no_tags, False, 42)),
        ("legacy_binary_v42", lambda: write_legacy("legacy_binary_v42", plain, True, 42)),
    ]
    for name, job in jobs:
        path, reader = job()
        with open(os.path.join(OUT, name + ".json"), "w") as f:
            json.dump(expected(path, reader), f, indent=1)
        print(name, os.path.getsize(path), "bytes")


if __name__ == "__main__":
    main()
