"""HDF5/XDMF output, atomic writes, checkpoints and bit-identical resume."""

import xml.etree.ElementTree as ET

import equinox as eqx
import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip import io
from jaxlip.model import run
from jaxlip.scenarios.rayleigh_taylor import rayleigh_taylor


@pytest.fixture(scope="module")
def small():
    # As in test_model, so that the compiled chunk of 3 steps is shared.
    return rayleigh_taylor(8, 8, per_side=3, courant=0.25, dt_max=50.0)


def _with_fields(state):
    """Per-particle fields of two ranks, to check their naming and component split."""
    capacity = state.swarm.capacity
    fields = {"plastic_strain": jnp.linspace(0.0, 1.0, capacity), "stress": jnp.ones((capacity, 3))}
    return eqx.tree_at(lambda s: s.swarm.fields, state, fields, is_leaf=lambda x: x is None)


def _datasets_named(xdmf_path):
    """Every DataItem of the file as (HDF5 file, dataset path, stated dimensions)."""
    for item in ET.parse(xdmf_path).getroot().iter("DataItem"):
        assert item.get("Format") == "HDF"
        file_name, dataset = item.text.strip().split(":")
        yield xdmf_path.parent / file_name, dataset, tuple(int(n) for n in item.get("Dimensions").split())


def test_xdmf_names_existing_datasets_with_their_shapes(small, tmp_path):
    model, state = small
    state, _, snapshots = run(
        model, state, 6, 3, on_output=lambda s: io.write_snapshot(tmp_path, "rt", model, _with_fields(s))
    )
    series = io.write_series(tmp_path / "rt.xdmf", snapshots)
    named = list(_datasets_named(series))
    assert len(named) == 2 * len(list(_datasets_named(snapshots[0])))
    for h5_path, dataset, dimensions in named:
        with h5py.File(h5_path, "r") as f:
            assert f[dataset].shape == dimensions, dataset

    root = ET.parse(snapshots[-1]).getroot()
    mesh_grid, particle_grid = root.findall("Domain/Grid/Grid")
    mesh = model.mesh
    assert mesh_grid.find("Topology").get("Dimensions") == f"{mesh.ny + 1} {mesh.nx + 1}"
    attributes = {a.get("Name"): a for a in mesh_grid.iter("Attribute")}
    assert set(attributes) == {"velocity", "pressure", "material_fraction_0", "material_fraction_1"}
    assert attributes["velocity"].find("DataItem").get("Dimensions") == f"{mesh.ny + 1} {mesh.nx + 1} 3"
    assert attributes["pressure"].get("Center") == "Cell"
    n_active = int(state.swarm.n_active)
    assert particle_grid.find("Topology").get("NumberOfElements") == str(n_active)
    names = {a.get("Name") for a in particle_grid.iter("Attribute")}
    assert names == {"material", "plastic_strain", "stress_0", "stress_1", "stress_2"}
    assert float(root.find("Domain/Grid/Time").get("Value")) == float(state.time)

    with h5py.File(tmp_path / "rt_000006.h5", "r") as f:
        fractions = f["mesh/material_fraction_0"][()] + f["mesh/material_fraction_1"][()]
        np.testing.assert_allclose(fractions, 1.0, rtol=1e-12)
        np.testing.assert_array_equal(f["particles/positions"][()], np.asarray(state.swarm.positions)[np.asarray(state.swarm.active)])


def _leaves(state):
    return [np.asarray(leaf) for leaf in jax.tree_util.tree_leaves(state)]


def test_resume_is_bit_identical(small, tmp_path):
    model, state = small
    state = _with_fields(state)  # fields travel through population control and the checkpoint
    straight, _, _ = run(model, state, 6, 3)
    first, _, _ = run(model, state, 3, 3)
    io.save_checkpoint(tmp_path / "checkpoint.h5", first)
    resumed, _, _ = run(model, io.resume(tmp_path / "checkpoint.h5", like=state), 3, 3)
    assert int(resumed.step) == 6
    for a, b in zip(_leaves(straight), _leaves(resumed), strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)


def test_resume_rejects_another_structure(small, tmp_path):
    _, state = small
    state = _with_fields(state)
    io.save_checkpoint(tmp_path / "checkpoint.h5", state)
    other = eqx.tree_at(lambda s: s.swarm.fields, state, {"plastic_strain": state.swarm.fields["plastic_strain"]})
    with pytest.raises(ValueError, match="leaves"):
        io.resume(tmp_path / "checkpoint.h5", like=other)


def test_failed_write_keeps_the_previous_file(small, tmp_path, monkeypatch):
    state = _with_fields(small[1])
    path = tmp_path / "checkpoint.h5"
    io.save_checkpoint(path, state)
    before = path.read_bytes()
    calls = []

    def failing(self, *args, **kwargs):
        calls.append(args[0])
        if len(calls) % 3 == 0:  # fails mid-file, in every write
            raise OSError("disk full (simulated)")
        return original(self, *args, **kwargs)

    original = h5py.Group.create_dataset
    monkeypatch.setattr(h5py.Group, "create_dataset", failing)
    later = eqx.tree_at(lambda s: s.time, state, state.time + 1.0)
    with pytest.raises(OSError, match="simulated"):
        io.save_checkpoint(path, later)
    with pytest.raises(OSError, match="simulated"):
        io.save_checkpoint(tmp_path / "fresh.h5", later)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.h5"]
