"""A new sqlite MLflow store starts as a copy of an empty one (navllm.tracking.mlflow_store.prepare_store)."""
import sqlite3

import mlflow
from mlflow.tracking import MlflowClient

from navllm.tracking.mlflow_store import empty_store_template, prepare_store, setup


def test_a_new_store_is_a_working_copy_of_the_template(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    template = empty_store_template()
    path = tmp_path / "nested" / "mlflow.db"
    prepare_store(f"sqlite:///{path}")
    assert path.is_file()
    with sqlite3.connect(path) as db, sqlite3.connect(template) as made:
        schema = "SELECT type, name, sql FROM sqlite_master ORDER BY name"
        assert db.execute(schema).fetchall() == made.execute(schema).fetchall()
        assert db.execute("SELECT * FROM alembic_version").fetchall() == \
            made.execute("SELECT * FROM alembic_version").fetchall()
    # MLflow takes it as its own: the Default experiment's artifacts under this directory, as
    # MLflow puts them, and runs log to it
    client = MlflowClient(tracking_uri=f"sqlite:///{path}")
    assert client.get_experiment("0").artifact_location == str(tmp_path / "mlruns" / "0")
    setup(f"sqlite:///{path}", "navllm-test")
    with mlflow.start_run() as run:
        mlflow.log_metric("loss", 0.5, step=1)
    assert client.get_run(run.info.run_id).data.metrics == {"loss": 0.5}
    assert not list(path.parent.glob(".mlflow.db.*")), "the temporary copy was left behind"


def test_an_existing_store_is_left_as_it_is(tmp_path):
    path = tmp_path / "mlflow.db"
    prepare_store(f"sqlite:///{path}")
    client = MlflowClient(tracking_uri=f"sqlite:///{path}")
    experiment = client.create_experiment("kept")
    before = path.read_bytes()
    prepare_store(f"sqlite:///{path}")
    assert path.read_bytes() == before and client.get_experiment(experiment).name == "kept"


def test_a_damaged_template_is_removed_and_mlflow_left_to_make_the_store(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    damaged = tmp_path / "cache" / "navllm" / f"mlflow-{mlflow.__version__}-empty.db"
    damaged.parent.mkdir(parents=True)
    damaged.write_bytes(b"not a database" * 100)
    path = tmp_path / "store" / "mlflow.db"
    prepare_store(f"sqlite:///{path}")
    assert not path.exists() and not damaged.exists()
    assert not list(path.parent.glob(".mlflow.db.*"))
