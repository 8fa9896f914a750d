r"""Structured grids as unstructured meshes (meshio), and mesh files.

:func:`grid_mesh` turns a vertex array shaped ``(N_1+1, ..., N_d+1, d)``
(``indexing="ij"``, physical coordinates, see :mod:`mkgrid.grid`) into a
:class:`meshio.Mesh`; :func:`save_mesh` and :func:`read_mesh` write and read
it as ``.vtu``, ``.vtk``, ``.xdmf`` or ``.msh``.

Numbering
---------
* **Points**: vertex ``(i_1, ..., i_d)`` is point
  ``np.ravel_multi_index((i_1, ..., i_d), grid_shape)`` (C order: the last
  index fastest), so ``mesh.points == vertices.reshape(-1, d)``.
* **Volume cells** (the first cell block): grid cell ``(i_1, ..., i_d)`` has
  C-order number ``c``; unsplit it is element ``c``, split into ``m``
  triangles (``m = 2``) or tetrahedra (``m = 6``) it is elements
  ``m c, ..., m c + m - 1``.  Corners are in VTK order and positively
  oriented for the undeformed grid: quads counter-clockwise
  ``(i,j), (i+1,j), (i+1,j+1), (i,j+1)``; hexahedra the bottom face
  (:math:`x_3` low) counter-clockwise, then the top face.
* **Boundary cells** (the second block, with ``boundary=True``): the sides in
  the order ``x_min, x_max, y_min, y_max[, z_min, z_max]`` (the sides
  :math:`x_k = a_k` and :math:`x_k = b_k` of the grid's box, i.e. index 0 and
  :math:`N_k` along axis ``k``), each side's facets in C order of the
  remaining axes.  They are ``line`` cells in 2-D, and in 3-D ``quad`` faces
  for hexahedra or ``triangle`` faces (two per grid face, the faces of the
  adjacent tetrahedra) for tetrahedra; all oriented with their normal
  pointing out of the box (lines run counter-clockwise around the domain).

Tags
----
* ``cell_data["boundary"]`` (int32): 0 for volume cells, ``1..2d`` for the
  sides in the order above (:data:`BOUNDARY_TAGS`).
* Gmsh physical groups: ``cell_data["gmsh:physical"]`` and
  ``cell_data["gmsh:geometrical"]`` (int32) give each side its tag ``1..2d``
  and the volume cells the tag ``2d + 1``; ``field_data`` names them,
  ``{"x_min": [1, d-1], ..., "domain": [2d+1, d]}`` (Gmsh's ``[tag, dim]``).
  scikit-fem reads them from ``.msh`` as ``mesh.boundaries["x_min"]`` etc. and
  ``mesh.subdomains["domain"]``.

Splits
------
* 2-D ``cells="triangle"``: each quad ``a b c e`` (counter-clockwise) is cut
  along the diagonal ``a c`` into ``(a, b, c), (a, c, e)`` or along ``b e``
  into ``(a, b, e), (b, c, e)``.  ``diagonal="shorter"`` (default) takes the
  shorter diagonal of the deformed quad (``a c`` on a tie) unless only the
  other one gives two positive triangles (a non-convex quad);
  ``"fixed"`` always ``a c`` (from vertex ``(i, j)`` to ``(i+1, j+1)``);
  ``"alternate"`` ``a c`` where ``i + j`` is even and ``b e`` where it is odd
  (the "union jack" pattern).  Any choice is conforming in 2-D.
* 3-D ``cells="tetra"``: the Kuhn (Freudenthal) split of every hexahedron into
  6 tetrahedra around its main diagonal from vertex ``(i, j, k)`` to
  ``(i+1, j+1, k+1)``, one per ordering of the axes.  Every cell uses the same
  diagonal direction, so each grid face is cut along its diagonal from its
  lowest to its highest vertex from both sides: the mesh is conforming
  (every interior triangle is shared by exactly two tetrahedra).
  ``diagonal`` has no effect in 3-D.

Data
----
``point_data`` fields are vertex arrays (grid shape, optionally with trailing
component axes) flattened like the points; ``cell_data`` fields are per-cell
arrays shaped ``(N_1, ..., N_d)`` (plus trailing axes), repeated for each
triangle or tetrahedron of a split cell; a boundary facet takes the value of
the cell it bounds.

Files and 2-D points
--------------------
``mesh.points`` of a 2-D grid have 2 columns.  VTK, VTU and Gmsh files need 3,
so :func:`save_mesh` writes 2-D points (and 2-component point/cell fields)
padded with a zero third component, for every format; :func:`read_mesh`
strips a third coordinate that is zero everywhere when the mesh has no 3-D
cells, and then also the third component of 3-component fields whose third
component is zero everywhere.

* ``.vtu``: VTK XML unstructured grid, binary, zlib-compressed.
* ``.vtk``: legacy VTK 4.2, binary (read by old and new VTK/ParaView).
* ``.xdmf`` (or ``.xmf``): XDMF 3 with the data inline as XML text, so no HDF5
  file and no h5py are needed.  (meshio 5.3's own XDMF writer and reader
  import h5py even for XML data, so :func:`save_mesh` and :func:`read_mesh`
  drive them without it; plain ``meshio.read`` of these files needs h5py.)
* ``.msh``: Gmsh MSH 2.2 ASCII, read by meshio and by scikit-fem
  (``MeshTri.load`` etc., which read through meshio and name
  ``mesh.boundaries`` and ``mesh.subdomains`` after the physical groups).
  MSH 4.1 is not used: meshio's 4.1 writer drops the physical groups unless
  it is given Gmsh's geometric entities.  The file holds the points, the
  cells, the physical and geometrical tags with their names, and the point
  data (``$NodeData``), but **no other cell data**: meshio 5.3 (and so
  scikit-fem) fails to read ``$ElementData`` of a file with more than one
  cell block.  :func:`read_mesh` rebuilds ``cell_data["boundary"]`` from the
  physical groups.

Only ``.msh`` keeps ``field_data`` (the group names); the other formats keep
the integer tags as cell data, named by :data:`BOUNDARY_TAGS` and
:data:`DOMAIN`.
"""

from __future__ import annotations

import logging
from itertools import permutations
from pathlib import Path

import meshio
import numpy as np
from meshio.xdmf import main as _xdmf

from .errors import InputError
from .grid import check_vertices
from .io import atomic_path

__all__ = ["grid_mesh", "save_mesh", "read_mesh", "BOUNDARY_TAGS", "SIDES", "DOMAIN", "FORMATS", "CELL_TYPES",
           "DIAGONALS"]

log = logging.getLogger(__name__)

#: the sides of the box in tag order (a 2-D grid has the first four)
SIDES = ("x_min", "x_max", "y_min", "y_max", "z_min", "z_max")
#: side name -> integer tag (``cell_data["boundary"]`` and the Gmsh physical tag); volume cells are 0 in
#: ``boundary`` and ``2 d + 1`` (:data:`DOMAIN`) as a Gmsh physical group
BOUNDARY_TAGS = {name: k + 1 for k, name in enumerate(SIDES)}
#: the Gmsh physical-group name of the volume cells
DOMAIN = "domain"
#: volume cell types by dimension (the first is the default)
CELL_TYPES = {2: ("quad", "triangle"), 3: ("hexahedron", "tetra")}
#: the 2-D triangle splits
DIAGONALS = ("shorter", "fixed", "alternate")
#: file suffix -> format name (``file_format`` of :func:`save_mesh`)
FORMATS = {".vtu": "vtu", ".vtk": "vtk", ".xdmf": "xdmf", ".xmf": "xdmf", ".msh": "gmsh"}
_GMSH_TAGS = ("gmsh:physical", "gmsh:geometrical")
_RESERVED = ("boundary",) + _GMSH_TAGS
_FACET = {"quad": "line", "triangle": "line", "hexahedron": "quad", "tetra": "triangle"}
_DIM = {"line": 1, "triangle": 2, "quad": 2, "tetra": 3, "hexahedron": 3}


def _suffixes() -> str:
    return ", ".join(FORMATS)


# -- building ---------------------------------------------------------------------------------------------------------




def _corner(idx: np.ndarray, bits) -> np.ndarray:
    """The cell corner ``bits`` of every cell: ``idx`` shifted by ``bits``, shaped like the cell grid."""
    return idx[tuple(slice(b, s - 1 + b) for b, s in zip(bits, idx.shape))]


def _quads(idx):
    return np.stack([_corner(idx, b) for b in ((0, 0), (1, 0), (1, 1), (0, 1))], axis=-1).reshape(-1, 4)


def _hexahedra(idx):
    bits = ((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1))
    return np.stack([_corner(idx, b) for b in bits], axis=-1).reshape(-1, 8)


def _tri_area(P, i, j, k):
    a, b, c = P[:, i], P[:, j], P[:, k]
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def _triangles(idx, points, diagonal):
    q = _quads(idx)                                     # a b c e
    if diagonal == "fixed":
        use_ac = np.ones(len(q), dtype=bool)
    elif diagonal == "alternate":
        ij = np.indices(tuple(s - 1 for s in idx.shape))
        use_ac = ((ij[0] + ij[1]) % 2 == 0).ravel()
    else:
        P = points[q]
        ac = np.sum((P[:, 2] - P[:, 0]) ** 2, axis=1)
        be = np.sum((P[:, 3] - P[:, 1]) ** 2, axis=1)
        ok_ac = (_tri_area(P, 0, 1, 2) > 0) & (_tri_area(P, 0, 2, 3) > 0)
        ok_be = (_tri_area(P, 0, 1, 3) > 0) & (_tri_area(P, 1, 2, 3) > 0)
        use_ac = np.where(ok_ac != ok_be, ok_ac, ac <= be)
    t_ac = np.stack([q[:, [0, 1, 2]], q[:, [0, 2, 3]]], axis=1)
    t_be = np.stack([q[:, [0, 1, 3]], q[:, [1, 2, 3]]], axis=1)
    return np.where(use_ac[:, None, None], t_ac, t_be).reshape(-1, 3)


def _kuhn_paths():
    """The 6 Kuhn tetrahedra as corner bit-vectors, each ordered to have positive volume."""
    out = []
    for perm in permutations(range(3)):
        path = [np.zeros(3, dtype=int)]
        for k in perm:
            path.append(path[-1] + np.eye(3, dtype=int)[k])
        if np.linalg.det(np.array(path[1:]) - path[0]) < 0:
            path[1], path[2] = path[2], path[1]
        out.append([tuple(int(x) for x in p) for p in path])
    return out


def _tetrahedra(idx):
    tets = [np.stack([_corner(idx, b) for b in path], axis=-1) for path in _kuhn_paths()]
    return np.stack(tets, axis=-2).reshape(-1, 4)


def _boundary(idx, cidx, volume_type):
    """Boundary facets of every side (tag order), their tag and the index of the grid cell each bounds."""
    d = idx.ndim
    facets, tags, owners = [], [], []
    for k in range(d):
        for upper in (False, True):
            V = np.take(idx, -1 if upper else 0, axis=k)
            C = np.take(cidx, -1 if upper else 0, axis=k).ravel()
            if d == 2:
                f = np.stack([V[:-1], V[1:]], axis=-1)
                outward = (k == 0) == upper          # +e_r turned clockwise is +e_x (k = 0) or -e_y (k = 1)
                f = f if outward else f[:, ::-1]
                m = 1
            else:
                quad = np.stack([_corner(V, b) for b in ((0, 0), (1, 0), (1, 1), (0, 1))], axis=-1).reshape(-1, 4)
                cyclic = k != 1                      # (k, r0, r1) cyclic: e_r0 x e_r1 = +e_k
                if cyclic != upper:
                    quad = quad[:, [0, 3, 2, 1]]     # reverse, keeping the lowest-to-highest diagonal 0-2
                if volume_type == "tetra":
                    f = np.stack([quad[:, [0, 1, 2]], quad[:, [0, 2, 3]]], axis=1).reshape(-1, 3)
                    m = 2
                else:
                    f, m = quad, 1
            facets.append(f.reshape(-1, f.shape[-1]))
            tags.append(np.full(len(facets[-1]), BOUNDARY_TAGS[SIDES[2 * k + upper]], dtype=np.int32))
            owners.append(np.repeat(C, m))
    return np.concatenate(facets), np.concatenate(tags), np.concatenate(owners)


def _fields(data, shape, what, npts_name):
    """Validate and flatten ``{name: array shaped shape + trailing}``."""
    out = {}
    if data is None:
        return out
    if not isinstance(data, dict):
        raise InputError(f"{what} must be a dict of name -> array, got {type(data).__name__}")
    for name, value in data.items():
        if not isinstance(name, str) or not name:
            raise InputError(f"{what} names must be non-empty strings, got {name!r}")
        if name in _RESERVED:
            raise InputError(f"{what} name {name!r} is reserved for the boundary tags")
        a = np.asarray(value)
        if a.shape[:len(shape)] != tuple(shape) or a.dtype.kind not in "iuf":
            raise InputError(f"{what}[{name!r}] must be a numeric array shaped {tuple(shape)} (+ components) "
                             f"({npts_name}), got {a.dtype} shape {a.shape}")
        out[name] = a.reshape((-1,) + a.shape[len(shape):])
    return out


def grid_mesh(vertices, *, cells: str | None = None, diagonal: str = "shorter", point_data=None, cell_data=None,
              boundary: bool = True) -> meshio.Mesh:
    """A structured grid as a meshio mesh of quads, triangles, hexahedra or tetrahedra, with boundary tags.

    Parameters
    ----------
    vertices : array_like, shape ``(N_1+1, N_2+1, 2)`` or ``(N_1+1, N_2+1, N_3+1, 3)``
        Vertex positions, ``indexing="ij"``.
    cells : str, optional
        2-D: ``"quad"`` (default) or ``"triangle"``; 3-D: ``"hexahedron"``
        (default) or ``"tetra"``.
    diagonal : str
        How 2-D quads are split into triangles: ``"shorter"`` (default),
        ``"fixed"`` or ``"alternate"`` (see the module docstring); no effect
        otherwise.
    point_data : dict of str to array_like, optional
        Vertex fields shaped like the grid (``(N_1+1, ...)``), scalar or with
        component axes (e.g. ``+ (d,)``).
    cell_data : dict of str to array_like, optional
        Cell fields shaped ``(N_1, ..., N_d)`` (plus component axes).
    boundary : bool
        Whether to add the boundary facets (second cell block).

    Returns
    -------
    meshio.Mesh
        Points ``(n, d)``; cell blocks ``[volume, facets]``; cell data
        ``boundary``, ``gmsh:physical``, ``gmsh:geometrical`` and the given
        fields; ``field_data`` with the Gmsh physical names.

    Raises
    ------
    InputError
        For a vertex array of the wrong shape, an unknown ``cells`` or
        ``diagonal``, or fields of the wrong shape or a reserved name.
    """
    v = check_vertices(vertices)
    d = v.shape[-1]
    if cells is None:
        cells = CELL_TYPES[d][0]
    if cells not in CELL_TYPES[d]:
        raise InputError(f"cells must be one of {', '.join(map(repr, CELL_TYPES[d]))} for a {d}-D grid, "
                         f"got cells={cells!r}")
    if diagonal not in DIAGONALS:
        raise InputError(f"diagonal must be one of {', '.join(map(repr, DIAGONALS))}, got diagonal={diagonal!r}")
    shape = v.shape[:-1]
    cell_shape = tuple(s - 1 for s in shape)
    points = v.reshape(-1, d).copy()
    pdata = _fields(point_data, shape, "point_data", "one value per vertex")
    cdata = _fields(cell_data, cell_shape, "cell_data", "one value per cell")
    idx = np.arange(points.shape[0]).reshape(shape)
    if cells == "triangle":
        volume = _triangles(idx, points, diagonal)
    else:
        volume = {"quad": _quads, "hexahedron": _hexahedra, "tetra": _tetrahedra}[cells](idx)
    m = len(volume) // int(np.prod(cell_shape))
    volume_owner = np.repeat(np.arange(int(np.prod(cell_shape))), m)
    domain_tag = 2 * d + 1
    blocks = [meshio.CellBlock(cells, volume)]
    owners = [volume_owner]
    btag = [np.zeros(len(volume), dtype=np.int32)]
    phys = [np.full(len(volume), domain_tag, dtype=np.int32)]
    field_data = {DOMAIN: np.array([domain_tag, d])}
    if boundary:
        facets, tags, owner = _boundary(idx, np.arange(int(np.prod(cell_shape))).reshape(cell_shape), cells)
        blocks.append(meshio.CellBlock(_FACET[cells], facets))
        owners.append(owner)
        btag.append(tags)
        phys.append(tags.copy())
        field_data = {name: np.array([BOUNDARY_TAGS[name], d - 1]) for name in SIDES[:2 * d]} | field_data
    out_cells = {"boundary": btag, "gmsh:physical": phys, "gmsh:geometrical": [p.copy() for p in phys]}
    for name, a in cdata.items():
        out_cells[name] = [a[o] for o in owners]
    return meshio.Mesh(points, blocks, point_data=pdata, cell_data=out_cells, field_data=field_data)


# -- files -------------------------------------------------------------------------------------------------------------


class _XmlXdmfWriter(_xdmf.XdmfWriter):
    """meshio's XDMF writer with the data inline as XML, without importing h5py."""

    def __init__(self, filename, mesh):
        from xml.etree import ElementTree as ET

        self.filename = Path(filename)
        self.data_format = "XML"
        self.data_counter = 0
        root = ET.Element("Xdmf", Version="3.0")
        grid = ET.SubElement(ET.SubElement(root, "Domain"), "Grid", Name="Grid")
        self.write_points(grid, mesh.points)
        self.write_cells(mesh.cells, grid)
        self.write_point_data(mesh.point_data, grid)
        self.write_cell_data(mesh.cell_data, grid)
        ET.ElementTree(root).write(filename)


class _XmlXdmfReader(_xdmf.XdmfReader):
    """meshio's XDMF reader, reading inline XML data without importing h5py (HDF5 data still need it)."""

    def _read_data_item(self, data_item, root=None):
        if "Reference" in data_item.attrib or data_item.attrib.get("Format") != "XML":
            return super()._read_data_item(data_item, root)
        dims = [int(s) for s in data_item.get("Dimensions").split()]
        data_type = data_item.attrib.get("DataType", data_item.attrib.get("NumberType", "Float"))
        dtype = _xdmf.xdmf_to_numpy_type[(data_type, data_item.get("Precision", "4"))]
        text = data_item.text or ""
        data = np.array(text.split(), dtype=dtype) if text.strip() else np.empty(0, dtype=dtype)
        return data.reshape(dims)


def _pad3(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim == 2 and a.shape[1] == 2:
        return np.column_stack([a, np.zeros(len(a), dtype=a.dtype)])
    return a


def _file_copy(mesh: meshio.Mesh, fmt: str) -> meshio.Mesh:
    """A copy of ``mesh`` as written: 3-D points and fields, Gmsh tags present."""
    cell_data = {name: [_pad3(a) for a in blocks] for name, blocks in mesh.cell_data.items()}
    point_data = {name: _pad3(a) for name, a in mesh.point_data.items()}
    if fmt == "gmsh":
        # meshio's ASCII Gmsh writer prints data with repr(): NumPy 2 scalars would come out as "np.float64(0.5)",
        # Python numbers (object arrays) as "0.5", exactly
        point_data = {name: a.astype(object) for name, a in point_data.items()}
        # meshio 5.3's MSH 2.2 reader (and so scikit-fem) fails on $ElementData when there are several cell blocks:
        # only the tags go to the file
        dropped = [name for name in cell_data if name not in _GMSH_TAGS]
        if dropped:
            log.info("MSH 2.2: cell data %s not written (the tags are)", ", ".join(dropped))
        cell_data = {name: blocks for name, blocks in cell_data.items() if name in _GMSH_TAGS}
        for tag in _GMSH_TAGS:
            cell_data.setdefault(tag, [np.zeros(len(c), dtype=np.int32) for c in mesh.cells])
    return meshio.Mesh(_pad3(mesh.points).astype(float), [meshio.CellBlock(c.type, np.asarray(c.data))
                                                          for c in mesh.cells],
                       point_data=point_data, cell_data=cell_data, field_data=dict(mesh.field_data))


def _write(fmt: str, path: Path, mesh: meshio.Mesh) -> None:
    if fmt == "xdmf":
        _XmlXdmfWriter(path, mesh)
    elif fmt == "gmsh":
        meshio.write(path, mesh, file_format="gmsh22", binary=False)
    elif fmt == "vtk":
        meshio.write(path, mesh, file_format="vtk42", binary=True)
    else:
        meshio.write(path, mesh, file_format="vtu", binary=True, compression="zlib")


def _format(path: Path, file_format, name: str = "path") -> str:
    if file_format is not None:
        if file_format not in set(FORMATS.values()):
            raise InputError(f"file_format must be one of {', '.join(sorted(set(FORMATS.values())))}, "
                             f"got file_format={file_format!r}")
        return file_format
    fmt = FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise InputError(f"{name} {str(path)!r}: unknown mesh file suffix {path.suffix!r}; supported: {_suffixes()}")
    return fmt


def check_mesh_path(path, *, name: str = "--mesh") -> Path:
    """Refuse, before any work, a mesh path with an unknown suffix, in a missing folder, or naming a folder.

    Returns
    -------
    Path
    """
    path = Path(path)
    _format(path, None, name)
    if not path.parent.is_dir():
        raise InputError(f"{name} {str(path)!r}: the folder {str(path.parent)!r} does not exist")
    if path.is_dir():
        raise InputError(f"{name} {str(path)!r} is a folder, not a file")
    return path


def save_mesh(mesh: meshio.Mesh, path, *, file_format: str | None = None) -> Path:
    """Write a mesh to a file, atomically, in the format its suffix names.

    Parameters
    ----------
    mesh : meshio.Mesh
        E.g. from :func:`grid_mesh`; not modified.
    path : str or path-like
        The file to write, in an existing folder: ``.vtu``, ``.vtk``,
        ``.xdmf``/``.xmf`` or ``.msh`` (see the module docstring).
    file_format : str, optional
        ``"vtu"``, ``"vtk"``, ``"xdmf"`` or ``"gmsh"`` (MSH 2.2 ASCII), to
        override the suffix.

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    InputError
        For an unknown suffix or format, a missing folder, or data the
        format cannot hold.

    Notes
    -----
    2-D points and 2-component fields are written with a zero third
    component.  ``.msh`` files hold no cell data besides the Gmsh tags (see
    the module docstring).  The file is written under a temporary name and renamed into
    place (:func:`mkgrid.io.atomic_path`): on failure nothing is left behind
    and an existing file is kept.
    """
    if not isinstance(mesh, meshio.Mesh):
        raise InputError(f"mesh must be a meshio.Mesh, got {type(mesh).__name__}")
    path = Path(path)
    fmt = _format(path, file_format)
    if not path.parent.is_dir():
        raise InputError(f"path {str(path)!r}: the folder {str(path.parent)!r} does not exist")
    if path.is_dir():
        raise InputError(f"path {str(path)!r} is a folder, not a file")
    copy = _file_copy(mesh, fmt)
    with atomic_path(path) as tmp:
        try:
            _write(fmt, tmp, copy)
        except meshio.WriteError as exc:
            msg = " ".join(str(exc).split())
            raise InputError(f"mesh: cannot be written as {fmt} to {str(path)!r}: {msg}") from exc
    log.info("wrote %s", path)
    return path


def _strip_2d(mesh: meshio.Mesh) -> meshio.Mesh:
    """Drop an all-zero third coordinate (and zero third components of fields) of a mesh without 3-D cells."""
    p = mesh.points
    if p.ndim != 2 or p.shape[1] != 3 or any(_DIM.get(c.type, 0) == 3 for c in mesh.cells) or np.any(p[:, 2] != 0):
        return mesh

    def strip(a):
        a = np.asarray(a)
        return a[:, :2] if a.ndim == 2 and a.shape[1] == 3 and not np.any(a[:, 2] != 0) else a

    return meshio.Mesh(p[:, :2].copy(), mesh.cells,
                       point_data={name: strip(a) for name, a in mesh.point_data.items()},
                       cell_data={name: [strip(a) for a in blocks] for name, blocks in mesh.cell_data.items()},
                       field_data=mesh.field_data, cell_sets=mesh.cell_sets)


def read_mesh(path) -> meshio.Mesh:
    """Read a mesh file written by :func:`save_mesh` (or any of those formats).

    Parameters
    ----------
    path : str or path-like
        A ``.vtu``, ``.vtk``, ``.xdmf``/``.xmf`` or ``.msh`` file.

    Returns
    -------
    meshio.Mesh
        2-D meshes (no 3-D cells, third coordinate zero everywhere) with
        2-column points; arrays in native byte order; where the file has no
        ``boundary`` cell data but Gmsh physical groups named like
        :data:`SIDES` (``.msh``), ``cell_data["boundary"]`` rebuilt from them.

    Raises
    ------
    InputError
        For a missing file, an unknown suffix, or a file that cannot be read.
    """
    path = Path(path)
    fmt = _format(path, None)
    if not path.is_file():
        raise InputError(f"path {str(path)!r}: {'a folder, not a mesh file' if path.is_dir() else 'no such file'}")
    try:
        if fmt == "xdmf":
            mesh = _XmlXdmfReader(str(path)).read()
        else:
            # the format's own reader: meshio.read prints a failed reader's error and exits the interpreter
            mesh = {"vtu": meshio.vtu.read, "vtk": meshio.vtk.read, "gmsh": meshio.gmsh.read}[fmt](str(path))
    except MemoryError:
        raise
    except ModuleNotFoundError as exc:
        raise InputError(f"path {str(path)!r}: reading this {fmt} file needs {exc.name}") from exc
    except Exception as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise InputError(f"path {str(path)!r}: not a readable {fmt} file ({msg:.200})") from exc
    _native(mesh)
    if "boundary" not in mesh.cell_data and "gmsh:physical" in mesh.cell_data and mesh.field_data:
        _boundary_from_groups(mesh)
    return _strip_2d(mesh)


def _native(mesh: meshio.Mesh) -> None:
    """Arrays in native byte order (legacy VTK files are big-endian)."""
    def fix(a):
        a = np.asarray(a)
        return a.astype(a.dtype.newbyteorder("=")) if a.dtype.byteorder not in ("=", "|") else a

    mesh.points = fix(mesh.points)
    for k, c in enumerate(mesh.cells):
        mesh.cells[k] = meshio.CellBlock(c.type, fix(c.data))
    for name in list(mesh.point_data):
        mesh.point_data[name] = fix(mesh.point_data[name])
    for name in list(mesh.cell_data):
        mesh.cell_data[name] = [fix(a) for a in mesh.cell_data[name]]


def _boundary_from_groups(mesh: meshio.Mesh) -> None:
    """``cell_data["boundary"]`` from the Gmsh physical groups named like :data:`SIDES` (others: 0)."""
    side = {}
    for name, (tag, dim) in ((n, np.ravel(v)[:2]) for n, v in mesh.field_data.items() if np.size(v) >= 2):
        if name in BOUNDARY_TAGS:
            side[(int(tag), int(dim))] = BOUNDARY_TAGS[name]
    if not side:
        return
    out = []
    for block, phys in zip(mesh.cells, mesh.cell_data["gmsh:physical"]):
        phys = np.asarray(phys)
        b = np.zeros(len(phys), dtype=np.int32)
        for (tag, dim), value in side.items():
            if dim == _DIM.get(block.type, -1):
                b[phys == tag] = value
        out.append(b)
    mesh.cell_data["boundary"] = out
