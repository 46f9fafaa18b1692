"""Links between a Prefect flow run and its MLflow parent run, both ways."""

from __future__ import annotations

from prefect.artifacts import create_link_artifact
from prefect.client.orchestration import get_client
from prefect.runtime import flow_run
from prefect.settings import get_current_settings
from prefect.utilities.urls import url_for

from selfpose.selflearn.mlflow_log import run_url, set_tags


def flow_run_ui_url(flow_run_id: str) -> str:
    """The Prefect UI page of a flow run: Prefect's own URL helper (its "View at" log line)
    when an API or UI URL is configured. Without one the run went to a temporary server,
    gone when the command ends (``prefect.runtime.flow_run.ui_url`` gives "None/..." there);
    its history stays in PREFECT_HOME's database, which ``prefect server start`` serves at
    the configured host and port (127.0.0.1:4200 by default): the link points there."""
    url = url_for("flow-run", obj_id=flow_run_id)
    if url:
        return url
    api = get_current_settings().server.api
    return f"http://{api.host}:{api.port}/runs/flow-run/{flow_run_id}"


def link_runs(mlflow_run_id: str, key: str) -> dict[str, str]:
    """Tag the MLflow run with the current Prefect flow run (id, name, UI URL) and publish
    a Prefect link artifact pointing at the MLflow run. Returns the ids and URLs."""
    prefect_id = str(flow_run.id)
    prefect_url = flow_run_ui_url(prefect_id)
    url = run_url(mlflow_run_id)
    set_tags(mlflow_run_id, {"prefect.flow_run_id": prefect_id, "prefect.flow_run_name": flow_run.name,
                             "prefect.flow_run_url": prefect_url})
    with get_client(sync_client=True) as client:
        run = client.read_flow_run(flow_run.id)
        client.update_flow_run(flow_run.id, tags=sorted({*run.tags, f"mlflow-run:{mlflow_run_id}"}))
    create_link_artifact(link=url, link_text=f"MLflow run {mlflow_run_id}", key=f"mlflow-{key}",
                         description="the MLflow parent run of this flow run")
    return {"prefect_flow_run_id": prefect_id, "prefect_flow_run_url": prefect_url, "mlflow_run_url": url}
