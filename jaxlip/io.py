"""Output a user opens in ParaView (HDF5 + XDMF), checkpoints and resume.

Snapshot ``<name>_<step>.h5`` (datasets) with its companion ``<name>_<step>.xdmf`` (XDMF 3,
HDF5 paths relative to it) holding a spatial collection of two grids:

- ``mesh``: ``2DCoRectMesh`` (origin and spacing, y before x as XDMF orders them);
  nodal ``velocity`` as a 3-component vector (z = 0, because ParaView's vectors are 3-D),
  cell-centred ``pressure`` and ``material_fraction_<m>`` (particle-weight fraction of
  material ``m`` per element).
- ``particles``: ``Polyvertex`` topology over the active particles only, ``XY`` geometry,
  ``material`` and every leaf of ``swarm.fields`` (trailing axes flattened into components
  ``<leaf>_<k>``).

``write_series`` gathers snapshot grids into one temporal collection (open this one).

Every file is written to a temporary file in its own directory and then renamed over the
target (``os.replace``, atomic on POSIX): a failure mid-write leaves the previous file, or
none, never a truncated one.

Checkpoints store every leaf of a ``State`` pytree (one dataset each, in flattening order,
with its ``jax.tree_util.keystr`` path as an attribute); ``resume`` rebuilds the pytree on
the structure of a template state and checks paths, shapes and dtypes. Values round-trip
exactly, so a resumed ``model.run`` repeats the uninterrupted run bit for bit.
"""

import os
import re
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from pathlib import Path

import equinox as eqx
import h5py
import jax
import jax.numpy as jnp
import numpy as np

from .mesh import Mesh
from .model import Model, State
from .swarm import integration_points


def atomic_write(path: str | os.PathLike, write: Callable[[Path], None], suffix: str = ".tmp") -> Path:
    """Call ``write(temporary_path)`` and rename the result onto ``path``; on any error the
    temporary file is removed and ``path`` keeps its previous content (or stays absent).

    ``suffix`` ends the temporary file's name (for writers that choose the format by it)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        # mkstemp creates the file 0600; give it the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


# Snapshot data (numpy, eager).


def material_fractions(model: Model, state: State, n_materials: int) -> np.ndarray:
    """``(n_materials, n_elements)`` share of each element's particle weight per material."""
    return np.asarray(_material_fractions(model.mesh, state.swarm, n_materials))


# Compiled once per mesh and capacity: run eagerly, the quadrature's lax.cond would be
# compiled anew at every snapshot (docs/performance.md).
@eqx.filter_jit
def _material_fractions(mesh, swarm, n_materials: int):
    element, _, weights, _ = integration_points(mesh, swarm)
    one_hot = jax.nn.one_hot(swarm.material, n_materials) * weights[:, None]
    per_element = jax.ops.segment_sum(one_hot, element, num_segments=mesh.n_elements)
    total = jnp.sum(per_element, axis=1, keepdims=True)
    return (per_element / jnp.where(total > 0, total, 1.0)).T


def _field_name(path) -> str:
    return re.sub(r"[^0-9A-Za-z]+", "_", jax.tree_util.keystr(path)).strip("_") or "field"


def _particle_fields(state: State) -> dict[str, np.ndarray]:
    """Active particles' material and fields as ``{name: (n_active,) array}``."""
    active = np.asarray(state.swarm.active)
    fields = {"material": np.asarray(state.swarm.material)[active]}
    for path, leaf in jax.tree_util.tree_flatten_with_path(state.swarm.fields)[0]:
        values = np.asarray(leaf)[active].reshape(int(active.sum()), -1)
        if values.dtype == bool:  # XDMF has no boolean number type
            values = values.astype(np.int8)
        name = _field_name(path)
        if values.shape[1] == 1:
            fields[name] = values[:, 0]
        else:
            fields.update({f"{name}_{k}": values[:, k] for k in range(values.shape[1])})
    return fields


def snapshot_data(model: Model, state: State) -> dict[str, np.ndarray]:
    """The datasets of a snapshot, keyed by their HDF5 path."""
    mesh = model.mesh
    active = np.asarray(state.swarm.active)
    material = np.asarray(state.swarm.material)
    n_materials = int(material[active].max()) + 1 if active.any() else 1
    velocity = np.asarray(mesh.to_grid(state.velocity))
    data = {
        "mesh/origin": np.array([mesh.y0, mesh.x0]),
        "mesh/spacing": np.array([mesh.hy, mesh.hx]),
        "mesh/velocity": np.concatenate([velocity, np.zeros(velocity.shape[:2] + (1,))], axis=-1),
        "mesh/pressure": np.asarray(state.pressure).reshape(mesh.ny, mesh.nx),
        "particles/positions": np.asarray(state.swarm.positions)[active],
        "particles/connectivity": np.arange(int(active.sum()), dtype=np.int64),
    }
    for m, fraction in enumerate(material_fractions(model, state, n_materials)):
        data[f"mesh/material_fraction_{m}"] = fraction.reshape(mesh.ny, mesh.nx)
    for name, values in _particle_fields(state).items():
        data[f"particles/{name}"] = values
    return data


# XDMF.


def _data_item(parent, h5_name: str, key: str, array: np.ndarray):
    kind = "Int" if np.issubdtype(array.dtype, np.integer) else "Float"
    item = ET.SubElement(
        parent,
        "DataItem",
        Dimensions=" ".join(str(n) for n in array.shape),
        NumberType=kind,
        Precision=str(array.dtype.itemsize),
        Format="HDF",
    )
    item.text = f"{h5_name}:/{key}"


def _attribute(grid, h5_name, key, array, center):
    kind = "Vector" if array.ndim == 3 else "Scalar"
    attribute = ET.SubElement(grid, "Attribute", Name=key.split("/")[-1], AttributeType=kind, Center=center)
    _data_item(attribute, h5_name, key, array)


def _mesh_grid(parent, mesh: Mesh, h5_name: str, data: dict):
    grid = ET.SubElement(parent, "Grid", Name="mesh", GridType="Uniform")
    ET.SubElement(grid, "Topology", TopologyType="2DCoRectMesh", Dimensions=f"{mesh.ny + 1} {mesh.nx + 1}")
    geometry = ET.SubElement(grid, "Geometry", GeometryType="ORIGIN_DXDY")
    for key in ("mesh/origin", "mesh/spacing"):
        _data_item(geometry, h5_name, key, data[key])
    _attribute(grid, h5_name, "mesh/velocity", data["mesh/velocity"], "Node")
    for key in sorted(k for k in data if k.startswith("mesh/") and (k == "mesh/pressure" or "fraction" in k)):
        _attribute(grid, h5_name, key, data[key], "Cell")


def _particle_grid(parent, h5_name: str, data: dict):
    n = data["particles/positions"].shape[0]
    grid = ET.SubElement(parent, "Grid", Name="particles", GridType="Uniform")
    topology = ET.SubElement(grid, "Topology", TopologyType="Polyvertex", NumberOfElements=str(n), NodesPerElement="1")
    _data_item(topology, h5_name, "particles/connectivity", data["particles/connectivity"])
    geometry = ET.SubElement(grid, "Geometry", GeometryType="XY")
    _data_item(geometry, h5_name, "particles/positions", data["particles/positions"])
    for key in sorted(k for k in data if k.startswith("particles/") and k not in ("particles/positions", "particles/connectivity")):
        _attribute(grid, h5_name, key, data[key], "Node")


def _snapshot_element(mesh: Mesh, time: float, h5_name: str, data: dict) -> ET.Element:
    collection = ET.Element("Grid", Name="snapshot", GridType="Collection", CollectionType="Spatial")
    ET.SubElement(collection, "Time", Value=repr(time))
    _mesh_grid(collection, mesh, h5_name, data)
    _particle_grid(collection, h5_name, data)
    return collection


def _write_xdmf(path: Path, grids: Sequence[ET.Element]) -> Path:
    root = ET.Element("Xdmf", Version="3.0")
    domain = ET.SubElement(root, "Domain")
    domain.extend(grids)
    tree = ET.ElementTree(root)
    ET.indent(tree)
    return atomic_write(path, lambda tmp: tree.write(tmp, encoding="utf-8", xml_declaration=True))


def _write_h5(path: Path, data: dict[str, np.ndarray], attributes: dict) -> Path:
    def write(tmp):
        with h5py.File(tmp, "w") as f:
            f.attrs.update(attributes)
            for key, array in data.items():
                f.create_dataset(key, data=array)

    return atomic_write(path, write)


def write_snapshot(
    directory: str | os.PathLike, name: str, model: Model, state: State, attributes: dict | None = None
) -> Path:
    """Write ``<name>_<step:06d>.h5`` and its ``.xdmf`` into ``directory``; returns the XDMF path.

    ``attributes`` (e.g. the run's parameters as a JSON string) go into the HDF5 root
    attributes beside ``time`` and ``step``.
    """
    stem = Path(directory) / f"{name}_{int(state.step):06d}"
    data = snapshot_data(model, state)
    time = float(state.time)
    _write_h5(stem.with_suffix(".h5"), data, {"time": time, "step": int(state.step), **(attributes or {})})
    grid = _snapshot_element(model.mesh, time, stem.with_suffix(".h5").name, data)
    return _write_xdmf(stem.with_suffix(".xdmf"), [grid])


def write_series(path: str | os.PathLike, snapshots: Sequence[str | os.PathLike]) -> Path:
    """One XDMF temporal collection of the snapshot XDMF files (same directory as ``path``,
    since their HDF5 references are relative)."""
    series = ET.Element("Grid", Name="series", GridType="Collection", CollectionType="Temporal")
    for snapshot in snapshots:
        series.append(ET.parse(snapshot).getroot().find("Domain/Grid"))
    return _write_xdmf(Path(path), [series])


# Checkpoints.


def save_checkpoint(path: str | os.PathLike, state: State) -> Path:
    """Every leaf of ``state`` as dataset ``state/<index>`` with its pytree path attribute."""
    leaves = jax.tree_util.tree_flatten_with_path(state)[0]

    def write(tmp):
        with h5py.File(tmp, "w") as f:
            f.attrs.update({"time": float(state.time), "step": int(state.step), "n_leaves": len(leaves)})
            for index, (key, leaf) in enumerate(leaves):
                dataset = f.create_dataset(f"state/{index:05d}", data=np.asarray(leaf))
                dataset.attrs["path"] = jax.tree_util.keystr(key)

    return atomic_write(path, write)


def resume(path: str | os.PathLike, like: State) -> State:
    """The ``State`` saved in ``path``, on the pytree structure of ``like`` (e.g. the run's
    initial state); raises ``ValueError`` if paths, shapes or dtypes differ."""
    template, treedef = jax.tree_util.tree_flatten_with_path(like)
    leaves = []
    with h5py.File(path, "r") as f:
        if f.attrs["n_leaves"] != len(template):
            raise ValueError(
                f"resume: {path} holds {f.attrs['n_leaves']} leaves, the template {len(template)}: a state of "
                "another layout (written by a jaxlip whose state differs, or another scenario); start the run anew"
            )
        for index, (key, leaf) in enumerate(template):
            dataset = f[f"state/{index:05d}"]
            expected = (jax.tree_util.keystr(key), np.shape(leaf), np.asarray(leaf).dtype)
            found = (dataset.attrs["path"], dataset.shape, dataset.dtype)
            if found != expected:
                raise ValueError(f"resume: leaf {index} of {path} is {found}, the template expects {expected}")
            leaves.append(jnp.asarray(dataset[()]))
    return jax.tree_util.tree_unflatten(treedef, leaves)
