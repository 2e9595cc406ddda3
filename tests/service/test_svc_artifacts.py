"""Artifacts behind fsspec: a local directory and a real S3-compatible server (moto)."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.core.artifacts import ArtifactStore, UnsafePath
from service.core.checkpoints import FsspecCheckpointStore


def test_local_store_is_atomic_and_lists(tmp_path: Path) -> None:
    store = ArtifactStore(str(tmp_path / "a"))
    store.put_bytes(("jobs", "job_1", "x.bin"), b"hello")
    assert store.get_bytes(("jobs", "job_1", "x.bin")) == b"hello"
    assert store.list(("jobs", "job_1")) == ["x.bin"]  # no temporary left behind
    assert store.list(("jobs", "nothing")) == []
    store.check()


@pytest.mark.parametrize("bad", ["..", "../etc", "a/b", "", ".hidden", "x" * 200, "a\\b"])
def test_user_input_never_becomes_a_path(tmp_path: Path, bad: str) -> None:
    store = ArtifactStore(str(tmp_path))
    with pytest.raises(UnsafePath):
        store.path("jobs", bad)
    with pytest.raises(UnsafePath):
        FsspecCheckpointStore(store, bad)


def exercise_checkpoints(store: ArtifactStore) -> None:
    ckpt = FsspecCheckpointStore(store, "job_abc", keep=2)
    assert ckpt.latest() is None
    for ep in (1, 2, 3):
        ckpt.save(ep, f"state-{ep}".encode())
    assert ckpt.latest() == (3, b"state-3")
    names = store.list(("jobs", "job_abc", "checkpoints"))
    assert names == ["ckpt-000002.pt", "ckpt-000003.pt"]
    # a fresh store object (another worker) sees the same latest checkpoint
    assert FsspecCheckpointStore(store, "job_abc").latest() == (3, b"state-3")


def test_checkpoints_on_a_directory(tmp_path: Path) -> None:
    exercise_checkpoints(ArtifactStore(str(tmp_path / "artifacts")))


@pytest.fixture
def s3_endpoint(monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    moto_server = pytest.importorskip("moto.server")
    pytest.importorskip("s3fs")
    import boto3

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for k, v in {"AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test", "AWS_DEFAULT_REGION": "us-east-1"}.items():
        monkeypatch.setenv(k, v)
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    url = f"http://127.0.0.1:{port}"
    boto3.client("s3", endpoint_url=url).create_bucket(Bucket="casrl")
    yield url
    server.stop()


def test_checkpoints_on_s3(s3_endpoint: str) -> None:
    store = ArtifactStore("s3://casrl/artifacts", endpoint_url=s3_endpoint, key="test", secret="test")
    exercise_checkpoints(store)
    store.check()
    assert store.uri("jobs", "job_abc").startswith("s3://casrl/artifacts/jobs/job_abc")
