"""The Prefect UI link a round tags on its MLflow run."""

from __future__ import annotations

from prefect.settings import (
    PREFECT_API_URL,
    PREFECT_SERVER_API_HOST,
    PREFECT_SERVER_API_PORT,
    PREFECT_UI_URL,
    temporary_settings,
)

from selfpose.flows.links import flow_run_ui_url

RUN = "966a5321-b38e-4d2b-b2ad-0b08596dcfa4"


def test_without_a_configured_url_the_link_points_where_prefect_server_start_serves():
    """The temporary server: no API or UI URL in the settings (Prefect's runtime gives "None/...");
    the run is kept in PREFECT_HOME's database, which `prefect server start` serves."""
    with temporary_settings(updates={PREFECT_SERVER_API_PORT: 4321},
                            restore_defaults={PREFECT_API_URL, PREFECT_UI_URL, PREFECT_SERVER_API_HOST}):
        assert flow_run_ui_url(RUN) == f"http://127.0.0.1:4321/runs/flow-run/{RUN}"


def test_a_configured_api_url_gives_prefects_own_ui_link():
    with temporary_settings(updates={PREFECT_API_URL: "http://prefect.example:4200/api"},
                            restore_defaults={PREFECT_UI_URL}):
        assert flow_run_ui_url(RUN) == f"http://prefect.example:4200/runs/flow-run/{RUN}"
