"""Hostile HDF5 dataset files (issue 23 findings 6 and 7): each test builds the real attack
file with h5py and checks that the reader refuses it naming the dataset, so no byte of
another file becomes a demo's actions and no 5 KB file makes a reader allocate gigabytes.

The size bombs run their reader in a child process under an address-space limit: without
the checks the child dies of MemoryError (the test fails) instead of eating the machine.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest
from support.demo_data import write_hdf5

from csp_core.dataset import (
    MAX_COMPRESSION_RATIO,
    UNSTORED_BYTES_ALLOWED,
    DatasetError,
    DatasetFile,
)
from csp_core.formats.convert import hdf5_to_lerobot

MARK = 4242.0  # the outside file's values: if one reaches a reader's output, the attack worked
ROOT = Path(__file__).resolve().parents[1]


def _victim(path: Path, t: int = 10) -> Path:
    """A valid one-demo file in our layout, then changed by each attack."""
    write_hdf5(path, episodes=1, t=t, cameras=())
    return path


def _outside_raw(tmp_path: Path, n: int) -> Path:
    p = tmp_path / "outside" / "secret.bin"
    p.parent.mkdir(exist_ok=True)
    p.write_bytes(np.full(n, MARK).tobytes())
    return p


def _replace_actions(path: Path, make) -> None:
    with h5py.File(path, "a") as f:
        g = f["data/demo_0"]
        t, a = g["actions"].shape
        del g["actions"]
        make(g, t, a)


def test_external_raw_storage_is_refused_naming_the_dataset(tmp_path):
    p = _victim(tmp_path / "ext.hdf5")
    secret = _outside_raw(tmp_path, 10 * 7)
    _replace_actions(
        p, lambda g, t, a: g.create_dataset("actions", (t, a), "f8", external=[(str(secret), 0, t * a * 8)])
    )
    with DatasetFile(p) as f, pytest.raises(DatasetError, match=r"demo_0/actions uses external raw storage"):
        f.load("demo_0")
    with pytest.raises(DatasetError, match="external raw storage"):
        hdf5_to_lerobot([p], tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_external_raw_storage_in_an_extra_group_is_refused_too(tmp_path):
    p = _victim(tmp_path / "ext_group.hdf5")
    secret = _outside_raw(tmp_path, 10)
    with h5py.File(p, "a") as f:
        f["data/demo_0"].create_group("client").create_dataset(
            "planned", (10,), "f8", external=[(str(secret), 0, 80)]
        )
    with DatasetFile(p) as f:
        f.load("demo_0")  # the demo's own arrays are fine
        with pytest.raises(DatasetError, match=r"demo_0/client/planned uses external raw storage"):
            f.groups("demo_0")
    with pytest.raises(DatasetError, match="client/planned uses external raw storage"):
        hdf5_to_lerobot([p], tmp_path / "out")


@pytest.mark.parametrize("where", ["data/demo_0/actions", "data/demo_0/obs/robot0_eef_pos", "data"])
def test_an_external_link_anywhere_is_refused_on_open(tmp_path, where):
    outside = tmp_path / "outside.h5"
    with h5py.File(outside, "w") as o:
        o["x"] = np.full((10, 7), MARK)
        o.create_group("g").create_group("demo_0")["actions"] = np.full((10, 7), MARK)
    p = _victim(tmp_path / "link.hdf5")
    with h5py.File(p, "a") as f:
        del f[where]
        f[where] = h5py.ExternalLink(str(outside), "/g" if where == "data" else "/x")
    with pytest.raises(DatasetError, match=rf"{where} is an external link to '{outside}'"):
        DatasetFile(p)
    with pytest.raises(DatasetError, match="is an external link"):
        hdf5_to_lerobot([p], tmp_path / "out")


def test_a_soft_link_inside_the_file_still_reads(tmp_path):
    p = _victim(tmp_path / "soft.hdf5")
    with h5py.File(p, "a") as f:
        g = f["data/demo_0"]
        g.move("actions", "actions_real")
        g["actions"] = h5py.SoftLink("/data/demo_0/actions_real")
    with DatasetFile(p) as f:
        assert f.load("demo_0").actions.shape == (10, 7)


def test_a_virtual_dataset_mapping_another_file_is_refused(tmp_path):
    outside = tmp_path / "outside.h5"
    with h5py.File(outside, "w") as o:
        o["x"] = np.full((10, 7), MARK)
    layout = h5py.VirtualLayout(shape=(10, 7), dtype="f8")
    layout[:] = h5py.VirtualSource(str(outside), "x", shape=(10, 7))
    p = _victim(tmp_path / "vds.hdf5")
    _replace_actions(p, lambda g, t, a: g.create_virtual_dataset("actions", layout))
    with DatasetFile(p) as f, pytest.raises(DatasetError, match=r"demo_0/actions is a virtual dataset"):
        f.load("demo_0")


# -- declared sizes ------------------------------------------------------------------------
def _declare_rows(path: Path, rows: int, chunks: tuple[int, int] = (1024, 7), **kw) -> None:
    """actions declared (rows, 7) float64 but with no chunk written: the 5 KB bomb (states
    dropped, so a demo that passes the checks loads whole)."""
    _replace_actions(path, lambda g, t, a: g.create_dataset("actions", (rows, a), "f8", chunks=chunks, **kw))
    with h5py.File(path, "a") as f:
        del f["data/demo_0/states"]


def _limited(code: str, limit_gib: float = 1.5) -> subprocess.CompletedProcess:
    """Run ``code`` in a child whose address space is capped, so a reader that believes a
    declared size dies of MemoryError instead of taking the machine's memory."""
    cap = int(limit_gib * 2**30)

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (cap, cap))

    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True, text=True, timeout=120, preexec_fn=limit, env=env, cwd=ROOT,
    )  # fmt: skip


def test_a_5kb_file_declaring_100m_rows_is_refused_before_allocating(tmp_path):
    p = _victim(tmp_path / "bomb.hdf5")
    _declare_rows(p, 100_000_000)
    assert p.stat().st_size < 64 * 1024
    out = _limited(
        f"""
        from csp_core.dataset import DatasetError, DatasetFile
        try:
            with DatasetFile({str(p)!r}) as f:
                f.load("demo_0", [])
        except DatasetError as exc:
            print("REFUSED", exc)
        """
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "REFUSED" in out.stdout and "demo_0/actions declares (100000000, 7) float64" in out.stdout


def test_csp_data_info_and_csp_train_loading_refuse_the_bomb(tmp_path):
    p = _victim(tmp_path / "bomb.hdf5")
    _declare_rows(p, 100_000_000, compression="gzip")
    out = _limited(
        f"""
        import sys
        from csp_data.cli import main
        from csp_core.dataset import DatasetError
        from csp_training.data import load_demos
        print("INFO_RC", main(["info", {str(p)!r}, "--json"]))
        try:
            load_demos([{str(p)!r}], ["robot0_eef_pos"])
        except DatasetError as exc:
            print("TRAIN_REFUSED", exc)
        """
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "INFO_RC 1" in out.stdout and "TRAIN_REFUSED" in out.stdout, out.stdout
    assert "demo_0/actions declares" in out.stderr  # csp-data's one error line


def test_declared_size_against_storage_at_the_compression_bound(tmp_path):
    """One chunk of 7 * 1024 float64 written: the dataset may declare up to
    MAX_COMPRESSION_RATIO times that, not one row more."""
    chunk_bytes = 1024 * 7 * 8
    max_rows = chunk_bytes * MAX_COMPRESSION_RATIO // (7 * 8)
    for rows, ok in ((max_rows, True), (max_rows + 1024, False)):
        p = _victim(tmp_path / f"ratio{rows}.hdf5")
        _declare_rows(p, rows)
        with h5py.File(p, "a") as f:
            f["data/demo_0/actions"][:1024] = 1.0  # one chunk allocated
        with DatasetFile(p, max_array_bytes=2**40) as f:
            ds = f._dataset("demo_0", "actions")
            assert ds.id.get_storage_size() == chunk_bytes
            if ok:
                assert f.read(ds, "demo_0/actions").shape == (rows, 7)
            else:
                with pytest.raises(DatasetError, match=r"the file holds 57344 bytes for it"):
                    f.read(ds, "demo_0/actions")


def test_a_small_unwritten_dataset_reads_as_its_fill_value(tmp_path):
    rows = UNSTORED_BYTES_ALLOWED // (7 * 8)
    p = _victim(tmp_path / "fill.hdf5")
    _declare_rows(p, rows, chunks=(64, 7), fillvalue=0.5)
    with DatasetFile(p) as f:
        a = f.load("demo_0", []).actions
    assert a.shape == (rows, 7) and np.all(a == 0.5)
    p2 = _victim(tmp_path / "fill2.hdf5")
    _declare_rows(p2, rows + 1, chunks=(64, 7))
    with DatasetFile(p2) as f, pytest.raises(DatasetError, match="but the file holds 0 bytes"):
        f.load("demo_0", [])


def test_contiguous_declared_without_storage_is_refused(tmp_path):
    p = _victim(tmp_path / "contig.hdf5")
    _replace_actions(p, lambda g, t, a: g.create_dataset("actions", (2_000_000, a), "f8"))  # never written
    with DatasetFile(p) as f, pytest.raises(DatasetError, match=r"declares \(2000000, 7\) float64"):
        f.load("demo_0", [])


def test_the_memory_budget_is_checked_before_reading(tmp_path):
    p = _victim(tmp_path / "ok.hdf5", t=100)
    with DatasetFile(p, max_array_bytes=100 * 20 * 8) as f:
        assert len(f.load("demo_0", [])) == 100  # states (100, 20) float64: exactly the budget
    budget = r"demo_0/actions declares \(100, 7\) float64 = 5600 bytes, over the 5599-byte budget"
    with DatasetFile(p, max_array_bytes=100 * 7 * 8 - 1) as f, pytest.raises(DatasetError, match=budget):
        f.load("demo_0", [])


def test_a_group_where_a_dataset_belongs_is_a_clear_error(tmp_path):
    p = _victim(tmp_path / "grp.hdf5")
    with h5py.File(p, "a") as f:
        del f["data/demo_0/states"]
        f["data/demo_0"].create_group("states")
    with DatasetFile(p) as f, pytest.raises(DatasetError, match=r"demo_0/states is a Group, not a dataset"):
        f.load("demo_0", [])
