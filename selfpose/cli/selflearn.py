"""``selfpose bootstrap``, ``selfpose round``, ``selfpose run`` (the main job) and
``selfpose serve`` (scheduled rounds): the edge where the self-learning flows start."""

from __future__ import annotations

from pathlib import Path

import typer

from selfpose.cli.app import app, preload
from selfpose.config import load_config
from selfpose.registry import client_modules


def _where_to_look() -> str:
    from selfpose.registry import tracking_uri

    uri = tracking_uri()
    ui = f"mlflow ui --backend-store-uri {uri}" if uri.startswith("sqlite") else f"open {uri}"
    return (f"MLflow: {ui}   (runs, nested steps, registered models and the champion alias)\n"
            "Prefect: prefect server start   (then http://127.0.0.1:4200 for flow runs; the temporary server "
            "used when PREFECT_API_URL is unset keeps its history in PREFECT_HOME)")


def ensure_services() -> None:
    """MLflow's store, then Prefect's API, up and answering before the flow starts."""
    from selfpose.cli.services import ensure_mlflow, ensure_prefect

    ensure_mlflow()
    ensure_prefect()


@app.command()
def bootstrap(
    models: Path | None = typer.Option(None, "--models", help="BOP models folder (mm); default: the shipped robot"),
    config: Path | None = typer.Option(None, "--config", help="YAML config (default configs/default.yaml)"),
    workdir: Path | None = typer.Option(None, "--workdir", help="where dataset and checkpoints go (default: config)"),
) -> None:
    """Round 0: simulate the objects, train detector + 6DPoseCNN, register both as `champion`."""
    preload("selfpose.flows.bootstrap", *client_modules())
    from selfpose.flows.bootstrap import bootstrap_flow

    load_config(config)  # bad config: one line, exit 2, before the flow starts
    ensure_services()
    s = bootstrap_flow(None if models is None else str(models), None if config is None else str(config),
                       None if workdir is None else str(workdir))
    v = {x["name"]: x["version"] for x in s["versions"]}
    typer.echo(f"bootstrap: simulated AUC {s['sim_eval']['auc']:.2f}, ADD<2cm {100 * s['sim_eval']['acc_2cm']:.1f}%;"
               f" registered {v}; champion: {s['decision']['reason']}")
    typer.echo(_where_to_look())


@app.command(name="round")
def round_(
    scenes: list[Path] = typer.Argument(..., help="BOP scene folders of newly captured data"),
    models: Path = typer.Option(..., "--models", help="BOP models folder of the target objects"),
    config: Path | None = typer.Option(None, "--config", help="YAML config (default configs/default.yaml)"),
    alias: str = typer.Option("champion", "--alias", help="registry alias of the models to start from"),
    out: Path | None = typer.Option(None, "--out", help="round folder (default: WORKDIR/rounds/round-HASH)"),
    camera_poses: str | None = typer.Option(None, "--camera-poses", help="device | slam (default: config)"),
    init_poses: list[Path] | None = typer.Option(
        None, "--init-poses", help="per scene (in order), initial poses in scene_gt.json format that replace the "
                                   "champion in stages 2-3"),
) -> None:
    """One self-learning round as one Prefect flow run. Re-run the same command to resume a
    failed round: finished steps are reused from Prefect's cache."""
    preload("selfpose.flows.self_learning_round", *client_modules())
    from selfpose.flows.self_learning_round import self_learning_round, validate_round

    params = {"scenes": [str(s) for s in scenes], "models_dir": str(models), "alias": alias,
              "config_path": None if config is None else str(config), "out_dir": None if out is None else str(out),
              "camera_poses": camera_poses, "init_poses": [str(p) for p in init_poses] if init_poses else None}
    validate_round(params)  # bad parameters: one line, exit 2, before any work
    ensure_services()
    s = self_learning_round(**params)
    _print_round(s)


def _print_round(s: dict) -> None:
    """The round in two lines: validation AUC (the promotion decides on it) and test AUC
    (reported, scored once per model), champion -> fine-tuned, then the decision."""
    d = s["decision"]
    if s["auc_before"] is None:
        typer.echo(f"round {Path(s['round_dir']).name}: not promoted: {d['reason']}")
        typer.echo(f"summary: {s['round_dir']}/summary.json")
        return
    sp = s["split"]
    typer.echo(f"round {Path(s['round_dir']).name}: validation AUC (decides) {s['val_auc_before']:.2f} -> "
               f"{s['val_auc_after']:.2f}; test AUC (reported) {s['test_auc_before']:.2f} (champion, no "
               f"fine-tuning) -> {s['test_auc_after']:.2f} (fine-tuned), test ADD<2cm "
               f"{100 * s['test_acc_2cm_before']:.1f}% -> {100 * s['test_acc_2cm_after']:.1f}% "
               f"[{sp['n_train']} train / {sp['n_val']} val / {sp['n_test']} test frames]; "
               f"{'PROMOTED' if d['promote'] else 'not promoted'}: {d['reason']}")
    if s.get("icp_auc_before") is not None and s.get("icp_auc_after") is not None:
        typer.echo(f"  with depth ICP refinement: test AUC {s['icp_auc_before']:.2f} -> {s['icp_auc_after']:.2f}")
    typer.echo(f"summary: {s['round_dir']}/summary.json")


@app.command()
def run(
    config: Path | None = typer.Option(None, "--config", help="YAML config (default configs/default.yaml)"),
    stage: str | None = typer.Option(None, "--stage", help="captured stage to run the round on (default: the first)"),
) -> None:
    """The main job: simulate, bootstrap the champion, then one self-learning round on a
    captured stage; prints the AUC before/after and where to look."""
    preload("selfpose.flows.bootstrap", "selfpose.flows.self_learning_round", *client_modules())
    from selfpose.flows.bootstrap import bootstrap_flow
    from selfpose.flows.self_learning_round import self_learning_round
    from selfpose.tasks.selflearn import call, synth_task

    cfg = load_config(config)
    cfg_path = None if config is None else str(config)
    work = Path(cfg.workdir).resolve()
    ensure_services()
    b = bootstrap_flow(None, cfg_path, str(work))
    typer.echo(f"bootstrap: simulated held-out AUC {b['sim_eval']['auc']:.2f}")
    dataset = work / "dataset"
    call(synth_task, cfg=cfg, dataset_dir=str(dataset), models_dir=None, train=False, stages=True)
    name = stage or cfg.sim.stages[0].name
    s = self_learning_round([str(dataset / "scenes" / name)], str(dataset / "models"), "champion", cfg_path,
                            str(work / "rounds" / name))
    _print_round(s)
    typer.echo(_where_to_look())


@app.command()
def serve(
    scenes: list[Path] = typer.Argument(..., help="BOP scene folders a scheduled round annotates"),
    models: Path = typer.Option(..., "--models", help="BOP models folder"),
    config: Path | None = typer.Option(None, "--config", help="YAML config"),
    cron: str | None = typer.Option(None, "--cron", help="cron schedule, e.g. '0 2 * * *'"),
    interval: int | None = typer.Option(None, "--interval", help="seconds between rounds"),
    name: str = typer.Option("selfpose-round", "--name", help="deployment name"),
) -> None:
    """Serve the round flow on a schedule (Prefect ``flow.serve``; needs a Prefect server:
    ``prefect server start`` and PREFECT_API_URL)."""
    from selfpose.flows.self_learning_round import self_learning_round, validate_round

    params = {"scenes": [str(s) for s in scenes], "models_dir": str(models),
              "config_path": None if config is None else str(config)}
    validate_round(params)
    if (cron is None) == (interval is None):
        raise typer.BadParameter("give exactly one of --cron or --interval")
    self_learning_round.serve(name=name, parameters=params, cron=cron, interval=interval)
