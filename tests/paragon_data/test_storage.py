"""Images in an object store (``[storage] images``): a real S3 server (moto's, over HTTP on this
machine) written by ``generate``'s workers, local and on a two-node Ray cluster, and read by the
stages after it, with the same bytes and results as images in the workspace folder."""

from __future__ import annotations

import itertools
import json
import logging
from pathlib import Path

import fsspec
import fsspec.config
import pyarrow.parquet as pq
import pytest
import s3fs
from moto.server import ThreadedMotoServer
from typer.testing import CliRunner

from paragon_data.cli import app
from paragon_data.config import ConfigError, StorageConfig
from paragon_data.generate import run_generation
from paragon_data.storage import ImageStore, image_store
from paragon_data.workspace import WorkspaceError, init_workspace, open_workspace
from tests.conftest import configured
from tests.paragon_data.test_generate import table_rows

runner = CliRunner()
_buckets = itertools.count()


@pytest.fixture(scope="module")
def s3_settings():
    """An S3 server on this machine, and the fsspec settings that reach it (``FSSPEC_S3_*``)."""
    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # the server logs every request
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    settings = {
        "FSSPEC_S3_ENDPOINT_URL": f"http://{host}:{port}",
        "FSSPEC_S3_KEY": "paragon-test",
        "FSSPEC_S3_SECRET": "paragon-test",
    }
    with pytest.MonkeyPatch.context() as patch:
        for name, value in settings.items():
            patch.setenv(name, value)
        fsspec.config.set_conf_env(fsspec.config.conf)  # fsspec reads the environment once, on import
        yield settings
    fsspec.config.conf.pop("s3", None)
    s3fs.S3FileSystem.clear_instance_cache()
    server.stop()


@pytest.fixture
def bucket(s3_settings) -> str:
    """A new empty bucket on the S3 server."""
    name = f"paragon-{next(_buckets)}"
    fsspec.filesystem("s3").mkdir(name)
    return name


def invoke(*args: object) -> str:
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result.output


def image_bytes(workspace) -> dict[str, bytes]:
    """Every image of the workspace's ``images`` table, by path, read from its store."""
    with workspace.connect(read_only=True) as con:
        paths = [r[0] for r in con.execute("SELECT path FROM images ORDER BY path").fetchall()]
    store = image_store(workspace)
    return {path: store.read(path) for path in paths}


def generate(workspace: Path, *options: object) -> None:
    invoke("generate", "-w", workspace, "--scenes", 10, "--width", 128, "--height", 96, "--seed", 5, *options)


def test_generate_to_s3_stores_what_the_workspace_folder_would_and_every_stage_reads_it(tmp_path, bucket) -> None:
    local, remote = tmp_path / "local", tmp_path / "remote"
    invoke("init", local)
    assert "images in s3://" in invoke("init", remote, "--images", f"s3://{bucket}/ws")
    generate(local)
    generate(remote, "--processes", 2)
    on_disk, on_s3 = open_workspace(local), open_workspace(remote)

    assert table_rows(on_s3) == table_rows(on_disk)  # the same run id, rows and paths
    expected = image_bytes(on_disk)
    assert image_bytes(on_s3) == expected and len(expected) >= 10
    assert not any(p.is_file() for p in (remote / "images").rglob("*"))
    objects = fsspec.filesystem("s3").find(f"{bucket}/ws")
    assert sorted(objects) == sorted(f"{bucket}/ws/{path.removeprefix('images/')}" for path in expected)

    # HITs, the model (its feature cache reads every before image) and the export read them from S3.
    batch = tmp_path / "batch"
    invoke("make-hits", "-w", remote, "--tasks", 5, "--pairs-per-hit", 5, "--gold-fraction", 0, "--out", batch)
    assert len(list((batch / "images").iterdir())) == 10
    evaluate = ("evaluate", "-c", "pretrained", "--split", "all", "--repeats", 1, "--no-progress", "--json")
    evaluations = [json.loads(invoke(*evaluate, "-w", ws)) for ws in (local, remote)]
    local_run, remote_run = (e["evaluations"][0] for e in evaluations)
    assert local_run["n_examples"] == 10 and local_run["metrics"] == remote_run["metrics"]
    invoke("export", "-w", remote, "--format", "hf", "--out", tmp_path / "hf")
    table = pq.read_table(sorted((tmp_path / "hf" / "data").glob("*.parquet"))[0])
    exported = {cell["path"]: cell["bytes"] for cell in table.column("before_image").to_pylist()}
    assert all(exported[Path(p).name] == data for p, data in expected.items() if Path(p).name in exported)


@pytest.mark.slow
def test_ray_workers_write_the_same_images_to_s3(make_workspace, bucket, tmp_path, ray_cluster) -> None:
    """The cluster was started before the S3 settings existed: they reach its workers with each task."""
    config = configured(seed=33, image_width=128, image_height=96, scenes_per_world=4)
    local = make_workspace("local")
    remote = init_workspace(tmp_path / "remote", images=f"s3://{bucket}/ray")
    run_generation(local, config, scenes=8)
    summary = run_generation(remote, config, scenes=8, backend="ray")
    assert summary.generated + summary.skipped == 8
    assert table_rows(remote) == table_rows(local)
    assert image_bytes(remote) == image_bytes(local)


def test_a_missing_object_names_its_uri(tmp_path, bucket) -> None:
    store = ImageStore(tmp_path, f"s3://{bucket}/ws")
    with pytest.raises(WorkspaceError, match=f"not at s3://{bucket}/ws/g1/0000/x.jpg"):
        store.read("images/g1/0000/x.jpg")


def test_many_images_come_back_in_order_and_a_missing_one_is_named(tmp_path, bucket) -> None:
    for store in (ImageStore(tmp_path / "ws"), ImageStore(tmp_path / "ws", f"s3://{bucket}/many")):
        paths = [f"images/g1/0000/{i}.jpg" for i in range(5)]
        store.write({path: bytes([i]) * 3 for i, path in enumerate(paths)})
        assert store.read_many(paths[::-1]) == [bytes([i]) * 3 for i in reversed(range(5))]
        with pytest.raises(WorkspaceError, match="g1/0000/9.jpg"):
            store.read_many([paths[0], "images/g1/0000/9.jpg"])


def test_writing_to_a_bucket_that_does_not_exist_fails_clearly(tmp_path, s3_settings) -> None:
    store = ImageStore(tmp_path, "s3://no-such-bucket/ws")
    with pytest.raises(WorkspaceError, match="cannot write the images s3://no-such-bucket/ws/g1/x.jpg"):
        store.write({"images/g1/x.jpg": b"data"})


@pytest.mark.parametrize("path", ["images/../paragon.toml", "/etc/passwd", "reports/x.png", "images", "images/a\\b"])
def test_a_path_from_data_cannot_leave_the_images_folder(tmp_path, path: str) -> None:
    for store in (ImageStore(tmp_path), ImageStore(tmp_path, f"file://{tmp_path}/store")):
        with pytest.raises(WorkspaceError, match="expected images/"):
            store.read(path)


def test_a_link_out_of_the_local_images_folder_is_refused(tmp_path) -> None:
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "x.jpg").write_bytes(b"secret")
    (tmp_path / "ws" / "images").mkdir(parents=True)
    (tmp_path / "ws" / "images" / "g1").symlink_to(outside)
    with pytest.raises(WorkspaceError, match="outside the workspace"):
        ImageStore(tmp_path / "ws").read("images/g1/x.jpg")


def test_a_file_uri_store_writes_whole_files_and_reads_them_back(tmp_path) -> None:
    store = ImageStore(tmp_path / "ws", f"file://{tmp_path}/store")
    store.write({"images/g1/0000/a.jpg": b"bytes"})
    assert (tmp_path / "store" / "g1" / "0000" / "a.jpg").read_bytes() == b"bytes"
    assert store.read("images/g1/0000/a.jpg") == b"bytes"
    assert not list((tmp_path / "store" / "g1" / "0000").glob(".*"))  # no temporary file left


@pytest.mark.parametrize(
    ("uri", "message"),
    [
        ("nosuch://bucket/x", "knows no filesystem 'nosuch'"),
        ("s3://", "expected a URI"),
        ("/mnt/images", "expected a URI"),
        ("s3://bucket/../other", "neither '..'"),
    ],
)
def test_a_bad_images_uri_is_refused(uri: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        StorageConfig(images=uri)


def test_init_refuses_a_bad_uri_and_another_store_for_an_existing_workspace(tmp_path) -> None:
    bad = runner.invoke(app, ["init", str(tmp_path / "bad"), "--images", "nosuch://x/y"])
    assert bad.exit_code != 0 and "nosuch" in bad.output
    assert not (tmp_path / "bad" / "paragon.toml").exists()
    invoke("init", tmp_path / "ws", "--images", "s3://bucket/a")
    again = runner.invoke(app, ["init", str(tmp_path / "ws"), "--images", "s3://bucket/b"])
    assert again.exit_code != 0 and "keeps images at 's3://bucket/a'" in again.output
    invoke("init", tmp_path / "ws")  # re-running without --images keeps the store
    assert open_workspace(tmp_path / "ws").config.storage.images == "s3://bucket/a"
