"""Where ``qdray ray-stop`` forgets the head it stopped: the file Ray reads for a plain
``ray.init()``, in the folder Ray's own rule picks."""

from pathlib import Path

from conftest import free_port
from ray._common.utils import get_ray_address_file

from qdray.distributed.head import ray_address_file, stop_head


def test_the_current_head_file_is_where_ray_keeps_it(monkeypatch, tmp_path):
    monkeypatch.setenv("RAY_TMPDIR", str(tmp_path))
    assert ray_address_file() == tmp_path / "ray" / "ray_current_cluster"
    assert ray_address_file() == Path(get_ray_address_file(None))
    monkeypatch.delenv("RAY_TMPDIR")
    monkeypatch.setenv("TMPDIR", str(tmp_path / "t"))
    (tmp_path / "t").mkdir()
    assert ray_address_file() == Path(get_ray_address_file(None))


def test_stopping_a_head_forgets_it_and_no_other(monkeypatch, tmp_path):
    monkeypatch.setenv("RAY_TMPDIR", str(tmp_path))
    port = free_port()  # nothing listens there: nothing to stop but the record
    record = tmp_path / "ray" / "ray_current_cluster"
    record.parent.mkdir()
    record.write_text(f"127.0.0.1:{port + 1}\n")
    assert stop_head(port) == 0
    assert record.read_text() == f"127.0.0.1:{port + 1}\n"  # another head's: kept
    record.write_text(f"127.0.0.1:{port}\n")
    assert stop_head(port) == 0
    assert not record.exists()
