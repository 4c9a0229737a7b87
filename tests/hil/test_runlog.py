"""A run folder as one tar stream: laid out from stat, read at any offset in bounded
pieces, hashed a step at a time, checked and unpacked; private files never served;
a damaged, truncated or padded stream refused naming what is wrong."""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from pathlib import Path

import pytest

from hil.runlog import LogFormatError, Reader, RunLog, find_runs, unpack
from tests.helpers.runs import REQUIRED, make_run


def stream(log: RunLog, piece: int = 90) -> bytes:
    while not log.hash_step(1000):  # small steps: the digests come over many calls
        pass
    r = Reader(log)
    try:
        return b"".join(r.read(o, piece) for o in range(0, log.size, piece))
    finally:
        r.close()


def test_a_run_folder_streams_as_a_tar_that_unpacks_to_the_same_files(tmp_path: Path) -> None:
    run = make_run(tmp_path / "runs", "run-1", ticks_bytes=12_345)
    (run / "mavlink.key").write_bytes(bytes(32))  # the demo's signing key: never served
    (run / ".params.json.123.tmp").write_text("x")  # an atomic write's temporary file
    (run / "link").symlink_to("/etc/hostname")
    (run / "sub").mkdir()
    [log] = find_runs(tmp_path / "runs", required=REQUIRED)
    assert [m.name for m in log.members] == ["config.toml", "initial.json", "params.json", "ticks"]
    assert log.size % 512 == 0 and log.time_utc == 1_800_000_000
    data = stream(log)
    assert len(data) == log.size
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        names = tar.getnames()
        manifest = json.loads(tar.extractfile("run-1.manifest.json").read())  # type: ignore[union-attr]
    assert names == ["run-1.manifest.json"] + [f"run-1/{m.name}" for m in log.members]
    for f in manifest["files"]:
        assert f["sha256"] == hashlib.sha256((run / f["name"]).read_bytes()).hexdigest()
    (tmp_path / "s.tar").write_bytes(data)
    got = unpack(tmp_path / "s.tar", tmp_path / "got")
    assert got == manifest
    assert sorted(p.name for p in (tmp_path / "got").iterdir()) == [m.name for m in log.members]
    for m in log.members:
        assert (tmp_path / "got" / m.name).read_bytes() == (run / m.name).read_bytes()


def test_any_offset_and_length_reads_the_same_bytes(tmp_path: Path) -> None:
    make_run(tmp_path / "runs", "r", ticks_bytes=3000)
    [log] = find_runs(tmp_path / "runs", required=REQUIRED)
    whole = stream(log)
    r = Reader(log)
    for ofs, n in [(0, 1), (511, 2), (1000, 90), (log.size - 5, 90), (log.size, 90), (7, 4000)]:
        assert r.read(ofs, n) == whole[ofs : ofs + n]
    r.close()


def test_runs_are_listed_oldest_first_without_the_one_under_way(tmp_path: Path) -> None:
    root = tmp_path / "runs"
    make_run(root, "b", t_s=1_800_000_200)
    make_run(root, "a", t_s=1_800_000_300)
    now = make_run(root, "c", t_s=1_800_000_100)
    (root / "half").mkdir()
    (root / "half" / "config.toml").write_text("")  # no tick record: not a run folder
    (root / "file").write_text("")
    assert [g.name for g in find_runs(root, required=REQUIRED)] == ["c", "b", "a"]
    assert [g.name for g in find_runs(root, required=REQUIRED, exclude=now)] == ["b", "a"]
    assert [g.name for g in find_runs(root, required=REQUIRED, limit=2)] == ["b", "a"]
    assert find_runs(tmp_path / "none", required=REQUIRED) == []


def _damaged(tmp_path: Path, how: str) -> Path:
    make_run(tmp_path / "runs", "r", ticks_bytes=4000)
    [log] = find_runs(tmp_path / "runs", required=REQUIRED)
    data = bytearray(stream(log))
    ticks_at = data.index(b"r/ticks") + 512 + 100
    if how == "flipped":
        data[ticks_at] ^= 1
    elif how == "truncated":
        del data[ticks_at:]
    elif how == "zeros":
        data[512:1024] = bytes(512)  # the manifest lost
    out = tmp_path / "s.tar"
    out.write_bytes(bytes(data))
    return out


@pytest.mark.parametrize(
    ("how", "says"),
    [("flipped", "ticks: SHA-256 differs"), ("truncated", "tar"), ("zeros", "manifest")],
)
def test_a_damaged_stream_is_refused_and_nothing_is_unpacked(
    tmp_path: Path, how: str, says: str
) -> None:
    s = _damaged(tmp_path, how)
    with pytest.raises(LogFormatError, match=says):
        unpack(s, tmp_path / "got")
    assert not (tmp_path / "got").exists()
    assert not any(p.name.startswith(".got") for p in tmp_path.iterdir())


def test_a_tar_with_a_member_the_manifest_lacks_is_refused(tmp_path: Path) -> None:
    make_run(tmp_path / "runs", "r", ticks_bytes=100)
    [log] = find_runs(tmp_path / "runs", required=REQUIRED)
    data = stream(log)[: -2 * 512]  # without the end-of-archive blocks
    extra = tarfile.TarInfo("../evil")
    extra.size = 3
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        tar.addfile(extra, io.BytesIO(b"bad"))
    (tmp_path / "s.tar").write_bytes(data + buf.getvalue())
    with pytest.raises(LogFormatError, match=r"lacks: \.\./evil"):
        unpack(tmp_path / "s.tar", tmp_path / "got")
    assert not (tmp_path / "evil").exists() and not (tmp_path / "got").exists()
