"""One object-store interface, two backends: the local folder and S3 (the real SeaweedFS)."""

from __future__ import annotations

import io
from pathlib import Path

import pytest

from services.storage import LocalStore, ObjectNotFound, ObjectStore, open_store
from services.storage import keys


@pytest.fixture(params=["local", pytest.param("s3", marks=[pytest.mark.servers, pytest.mark.slow])])
def store(request, tmp_path: Path) -> ObjectStore:
    if request.param == "local":
        return open_store((tmp_path / "store").as_uri())
    endpoint = request.getfixturevalue("s3_endpoint")
    bucket = request.getfixturevalue("s3_bucket")
    return open_store(f"s3://{bucket}/deployment-a", endpoint_url=endpoint, access_key="k", secret_key="s")


def test_put_get_list_delete(store: ObjectStore, tmp_path: Path) -> None:
    data = bytes(range(256)) * 100
    store.put_bytes("episodes/e1/recording.mcap", data)
    src = tmp_path / "f.bin"
    src.write_bytes(b"hello")
    store.put_file("episodes/e1/x/a.txt", src)
    store.put_stream("episodes/e2/y", io.BytesIO(b"other"))
    assert store.get_bytes("episodes/e1/recording.mcap") == data
    assert store.size("episodes/e1/recording.mcap") == len(data)
    assert store.size("episodes/e1/none") is None and not store.exists("episodes/e1/none")
    assert store.list("episodes/e1/") == ["episodes/e1/recording.mcap", "episodes/e1/x/a.txt"]
    assert store.list("episodes/e") == ["episodes/e1/recording.mcap", "episodes/e1/x/a.txt", "episodes/e2/y"]
    dst = tmp_path / "out" / "r.mcap"
    dst.parent.mkdir()
    store.get_file("episodes/e1/recording.mcap", dst)
    assert dst.read_bytes() == data
    store.put_bytes("episodes/e1/x/a.txt", b"replaced")
    assert store.get_bytes("episodes/e1/x/a.txt") == b"replaced"
    assert store.delete_prefix("episodes/e1/") == 2
    assert store.list("episodes/") == ["episodes/e2/y"]
    store.delete("episodes/e2/y")
    store.delete("episodes/e2/y")  # deleting twice is fine
    assert store.list("") == []
    with pytest.raises(ObjectNotFound):
        store.get_bytes("episodes/e2/y")
    with pytest.raises(ObjectNotFound):
        store.get_file("episodes/e2/y", tmp_path / "never")
    assert not (tmp_path / "never").exists()
    store.ping()


def test_folder_round_trip_writes_the_manifest_last(store: ObjectStore, tmp_path: Path) -> None:
    folder = tmp_path / "run"
    (folder / "depth" / "keyframes").mkdir(parents=True)
    (folder / "manifest.json").write_text("{}")
    (folder / "a.csv").write_text("a")
    (folder / "depth" / "keyframes" / "7.npz").write_bytes(b"\x00" * 10)
    prefix = keys.artifact_prefix("e1", "depth", "0123456789abcdef")
    written = store.upload_folder(folder, prefix)
    assert written[-1] == prefix + "manifest.json" and len(written) == 3
    out = tmp_path / "back"
    store.download_folder(prefix, out)
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()) == \
        ["a.csv", "depth/keyframes/7.npz", "manifest.json"]
    assert (out / "depth/keyframes/7.npz").read_bytes() == b"\x00" * 10


def test_replace_folder_never_leaves_a_kept_file_absent(store: ObjectStore, tmp_path: Path) -> None:
    """A second publisher replacing the label folder with the same files: a reader that lists
    the prefix mid-way still opens every key it listed (the fleet's resent-part race)."""
    prefix = keys.labels_prefix("e1")
    old, new = tmp_path / "old", tmp_path / "new"
    for folder, names in ((old, ("a.csv", "stale.csv")), (new, ("a.csv", "b.csv"))):
        folder.mkdir()
        for n in names:
            (folder / n).write_text(f"{folder.name}:{n}")
    store.upload_folder(old, prefix)
    seen = []
    put = store.put_file

    def put_and_read(key: str, path: Path) -> None:  # a reader between every write
        put(key, path)
        seen.extend(store.get_bytes(k) for k in store.list(prefix))

    store.put_file = put_and_read
    try:
        assert store.replace_folder(new, prefix) == [prefix + "a.csv", prefix + "b.csv"]
    finally:
        del store.put_file
    assert len(seen) == 5  # 2 listed after the first write, 3 after the second: none missing
    assert store.list(prefix) == [prefix + "a.csv", prefix + "b.csv"]
    assert store.get_bytes(prefix + "a.csv") == b"new:a.csv"


def test_keys_are_deterministic_and_checked() -> None:
    assert keys.artifact_prefix("e", "head", "h") == "episodes/e/head/h/"
    assert keys.manifest_key(keys.artifact_prefix("e", "head", "h")) == "episodes/e/head/h/manifest.json"
    assert keys.recording_key("e") == "episodes/e/recording.mcap"
    assert keys.labels_prefix("e") == "episodes/e/labels/"
    assert keys.part_key("e", 3) == "uploads/e/parts/000003"
    for bad in ("/abs", "a/../b", "a//b", "../x", ""):
        with pytest.raises(ValueError):
            keys.check_key(bad)


def test_local_store_never_escapes_its_root(tmp_path: Path) -> None:
    s = LocalStore(tmp_path / "root")
    with pytest.raises(ValueError):
        s.put_bytes("../outside", b"x")
    assert not (tmp_path / "outside").exists()
