"""Self-learning rounds benchmark (issue 5): the paper's Tables 1-2 and the round's
reproducibility and resumability, all through the real flows (Prefect + MLflow).

Protocol (docs/architecture.md §7), on ``$SELFPOSE_BENCH_CONFIG`` (default ``configs/default.yaml``):
bootstrap on the simulation (round 0); round 1 annotates the second captured stage with the
champion, splits the stage's frames into contiguous blocks (train / validation / test,
``round.split_fractions``, default 2/3, 1/6, 1/6), fine-tunes on the train block's
pseudo-labels, decides the promotion on the validation block and scores the test block once
per model against ground truth (frames the champion did not label included: a model that
finds nothing there counts a miss); round 2 does the same on the third stage, starting from
round 1's champion. Table 1: test-block AUC without and with fine-tuning per round (the
validation AUCs beside, marked as the ones the promotion decided on), and a record of
which split each choice was made on (``CHOICES``). Table 2: seconds per annotation
stage and frames/min of the rounds' annotation (detector boxes). Then: the first round
re-run unchanged (time and label hash vs the first run), and a round killed in its
fine-tune step and resumed (which stages were redone).

All rounds talk to one long-lived Prefect server started here (``prefect server start``,
as a scheduled deployment would), so the ~13 s start of Prefect's temporary server is not
charged to any single round; the re-run is also timed once with a temporary server
(``PREFECT_API_URL`` unset) to show that fixed cost.

``$SELFPOSE_BENCH_BACKGROUNDS`` (a real capture, e.g. ``../shared/data/7scenes_kitchen_raw_500_999``)
runs the benchmark's main case (docs/architecture.md §7): the captured stages composited into
that capture (``selfpose synth --backgrounds``, config default ``configs/composite.yaml``), the
bootstrap trained on the simulation of the same (scaled) models; results go to
``results/round_composite.{json,md}``. ``$SELFPOSE_BENCH_SEED`` sets the config's top-level
``seed`` (results ``..._seed<N>``); ``$SELFPOSE_BENCH_TABLE1_ONLY=1`` leaves out the re-run and
the killed-and-resumed round; ``$SELFPOSE_BENCH_REUSE_BOOTSTRAP=1`` takes the champions of a
bootstrap already finished in the same benchmark folder (same models, seed and training
configuration) instead of training it again.

``$SELFPOSE_BENCH_CAMERA_POSES`` (device | slam) overrides the config's camera poses for the
rounds' annotation; results then go to ``results/round_<camera poses>.{json,md}``.
MLflow and Prefect state go to ``$SELFPOSE_BENCH_DIR`` (default ``outputs/bench_round``).
Results: ``benchmarks/results/round.{json,md}``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from contextlib import contextmanager
from pathlib import Path

from benchmarks.common import markdown, write_results

REPO = Path(__file__).resolve().parent.parent
PAPER_TABLE1 = {"round 1": (87.30, 95.76), "round 2": (87.98, 95.75)}
# which split each choice behind Table 1 was made on (docs/architecture.md §7)
CHOICES = {
    "promotion (round.min_gain)": "validation block (each round, in this run)",
    "crops per label, fine-tuning epochs, replay share, the round's detector start (round.finetune_crops_per_instance, "
    "finetune_epochs_*, finetune_replay_share, finetune_detector_from)": "composited stage 2's validation block at seed 0, outside this run "
    "(docs/experiments.md, 2026-12-24); at seed 1 those frames fall in the test block",
    "fine-tuning learning rate, weight average, re-crop points, pose_top_k, detector epochs": "the simulated stages' "
    "test thirds under the random split used before the block protocol (docs/experiments.md), outside this run",
    "annotation gates and ICP thresholds (annotate.*)": "the simulated stages, bench_generalize's tune cells, the "
    "kitchen's frames 500-749 and composited stage 1, outside this run",
    "the refiner's gate (pose.model.refine_gate)": "composited stage 2's validation blocks at seeds 0 and 1, with "
    "the round-1 champions and fine-tuned models of the runs before, outside this run (docs/experiments.md, "
    "2026-12-25 morning); why the refiner failed was first seen on seed 0's test block",
    "split fractions and block order (round.split_fractions, split_seed)": "not tuned (config)",
}


def _env(work: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("MLFLOW_TRACKING_URI", f"sqlite:///{work / 'mlflow.db'}")
    env.setdefault("PREFECT_HOME", str(work / "prefect"))
    return env


@contextmanager
def prefect_server(env: dict[str, str], log: Path):
    """A long-lived ``prefect server start`` on a free local port; yields its API URL."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}/api"
    with open(log, "wb") as fh:
        p = subprocess.Popen([sys.executable, "-m", "prefect", "server", "start", "--host", "127.0.0.1",
                              "--port", str(port)], env=env, stdout=fh, stderr=subprocess.STDOUT,
                             start_new_session=True)
        try:
            for _ in range(240):
                try:
                    with urllib.request.urlopen(f"{url}/health", timeout=2) as r:
                        if r.status == 200:
                            break
                except OSError:
                    pass
                if p.poll() is not None:
                    raise RuntimeError(f"prefect server exited ({p.returncode}); see {log}")
                time.sleep(0.5)
            else:
                raise RuntimeError(f"prefect server did not answer in 120 s; see {log}")
            yield url
        finally:
            os.killpg(p.pid, signal.SIGTERM)
            p.wait(timeout=30)


def _cli(args: list[str], env: dict[str, str], cwd: Path) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "selfpose.cli.app", *args], env=env, cwd=cwd, check=True)
    return time.perf_counter() - t0


def _kill_in_finetune(args: list[str], env: dict[str, str], cwd: Path, finetune_dir: Path) -> bool:
    """Start a round, kill it (SIGKILL) once its fine-tune step has written a checkpoint."""
    p = subprocess.Popen([sys.executable, "-m", "selfpose.cli.app", *args], env=env, cwd=cwd,
                         start_new_session=True)
    while p.poll() is None:
        if any(finetune_dir.glob("*.pt")):
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
            return True
        time.sleep(0.5)
    return False


def main() -> None:
    from selfpose.config import load_config

    backgrounds = os.environ.get("SELFPOSE_BENCH_BACKGROUNDS")
    default_cfg = REPO / "configs" / ("composite.yaml" if backgrounds else "default.yaml")
    cfg_path = Path(os.environ.get("SELFPOSE_BENCH_CONFIG", default_cfg)).resolve()
    seed = os.environ.get("SELFPOSE_BENCH_SEED")
    work = Path(os.environ.get("SELFPOSE_BENCH_DIR", REPO / "outputs" / "bench_round")).resolve()
    work.mkdir(parents=True, exist_ok=True)
    if seed is not None:
        cfg_path = seeded_config(cfg_path, int(seed), work)
    cfg = load_config(cfg_path)
    env = _env(work)
    # the temporary server of the timed re-run keeps its own database (the long-lived one holds
    # PREFECT_HOME's); task results, and so the cache, stay in PREFECT_HOME/storage for both
    env_temporary = {**env, "PREFECT_API_DATABASE_CONNECTION_URL": f"sqlite+aiosqlite:///{work / 'prefect_temp.db'}"}
    with prefect_server(env, work / "prefect_server.log") as api_url:
        _run(cfg, cfg_path, work, {**env, "PREFECT_API_URL": api_url}, env_temporary,
             Path(backgrounds).resolve() if backgrounds else None, seed,
             os.environ.get("SELFPOSE_BENCH_TABLE1_ONLY") == "1")


def _rerun_and_resume(rounds, stages, times, t_boot, dataset: Path, wd: Path, cfg_path: Path, cam_args,
                      env, env_temporary_server, work: Path) -> dict:
    """Round 1 re-run unchanged (long-lived and temporary Prefect server) and a round killed in
    its fine-tune step and resumed; returns the "rerun/resume" record."""
    # Re-run round 1 unchanged: the same champion as its first run, everything from the cache.
    from selfpose import registry

    os.environ.update({k: env[k] for k in ("MLFLOW_TRACKING_URI",)})
    r1 = rounds[0]
    champ = r1["champion"]

    def reset_champion() -> None:  # a re-run starts from round 1's champion, not the model it promoted
        registry.set_alias(champ["pose_name"], champ["pose_version"])
        if champ.get("detector_version"):
            registry.set_alias(champ["detector_name"], champ["detector_version"])

    reset_champion()
    out1 = Path(r1["round_dir"])
    t_rerun = _cli(["round", str(dataset / "scenes" / stages[0]), "--models", str(dataset / "models"),
                    "--config", str(cfg_path), "--out", str(out1), *cam_args], env, work)
    rerun = json.loads((out1 / "summary.json").read_text())
    reset_champion()
    t_rerun_temp = _cli(["round", str(dataset / "scenes" / stages[0]), "--models", str(dataset / "models"),
                         "--config", str(cfg_path), "--out", str(out1), *cam_args], env_temporary_server, work)
    rerun_temp = json.loads((out1 / "summary.json").read_text())

    # Kill a round in its fine-tune step (a fresh round folder, round 1's champion and scene), resume it.
    out_k = wd / "rounds" / "killed"
    shutil.rmtree(out_k, ignore_errors=True)  # a checkpoint left by an earlier benchmark would end it at once
    reset_champion()
    args = ["round", str(dataset / "scenes" / stages[0]), "--models", str(dataset / "models"),
            "--config", str(cfg_path), "--out", str(out_k), *cam_args]
    killed = _kill_in_finetune(args, env, work, out_k / "finetune")
    t_resume = _cli(args, env, work)
    resumed = json.loads((out_k / "summary.json").read_text())
    ann = json.loads((out_k / "annotations" / stages[0] / "summary.json").read_text())

    return {"table": "rerun/resume", "bootstrap_s": t_boot, "round1_first_s": times[1], "round1_rerun_s": t_rerun,
             "rerun_share": t_rerun / times[1], "same_label_hash": rerun["label_versions"] == r1["label_versions"],
             "rerun_temporary_server_s": t_rerun_temp,
             "same_label_hash_temporary_server": rerun_temp["label_versions"] == r1["label_versions"],
             "killed_in_finetune": killed, "resume_s": t_resume,
             "resumed_cached_annotation_stages": len(ann.get("cached_stages", [])),
             "resumed_auc_after": resumed["auc_after"]}


def reuse_bootstrap(summary_path: Path, env: dict[str, str]) -> str:
    """Make the versions an earlier bootstrap in this benchmark's folder registered (its
    ``summary.json``) the champions again (a round before may have promoted others); returns
    what Table 1's ``bootstrap_s`` records instead of a time."""
    from selfpose import registry

    os.environ["MLFLOW_TRACKING_URI"] = env["MLFLOW_TRACKING_URI"]
    summary = json.loads(summary_path.read_text())
    for v in summary["versions"]:
        registry.set_alias(v["name"], int(v["version"]))
    return f"reused ({summary_path})"


def seeded_config(cfg_path: Path, seed: int, work: Path) -> Path:
    """A copy of the YAML config at ``cfg_path`` with its top-level ``seed`` set, written to
    ``work/<name>_seed<seed>.yaml``; returns its path."""
    import yaml

    from selfpose.io.files import atomic_write_text

    raw = yaml.safe_load(cfg_path.read_text()) or {}
    raw["seed"] = seed
    return atomic_write_text(work / f"{cfg_path.stem}_seed{seed}.yaml", yaml.safe_dump(raw, sort_keys=False))


def _run(cfg, cfg_path: Path, work: Path, env: dict[str, str], env_temporary_server: dict[str, str],
         backgrounds: Path | None = None, seed: str | None = None, table1_only: bool = False) -> None:
    cam = os.environ.get("SELFPOSE_BENCH_CAMERA_POSES")  # device | slam; unset: the config's
    cam_args = ["--camera-poses", cam] if cam else []
    wd = Path(cfg.workdir) if Path(cfg.workdir).is_absolute() else work / cfg.workdir
    if backgrounds is not None:  # stages composited into the real capture; models scaled as they are there
        dataset = wd / "composite"
        _cli(["synth", "--config", str(cfg_path), "--backgrounds", str(backgrounds), "--out", str(dataset),
              "--no-train", "--no-progress"], env, work)
        boot = wd / "bootstrap" / "summary.json"
        if os.environ.get("SELFPOSE_BENCH_REUSE_BOOTSTRAP") == "1" and boot.is_file():
            t_boot = reuse_bootstrap(boot, env)
        else:
            t_boot = _cli(["bootstrap", "--models", str(dataset / "models"), "--config", str(cfg_path),
                           "--workdir", str(wd)], env, work)
        stages = [s.name for s in cfg.sim.composite.stages][1:3]
    else:
        t_boot = _cli(["bootstrap", "--config", str(cfg_path), "--workdir", str(wd)], env, work)
        dataset = wd / "dataset"
        _cli(["synth", "--config", str(cfg_path), "--out", str(dataset), "--no-train", "--no-progress"], env, work)
        stages = [s.name for s in cfg.sim.stages][1:3] or [cfg.sim.stages[0].name]
    rounds, times = [], {}
    for k, st in enumerate(stages, start=1):
        out = wd / "rounds" / f"round{k}-{st}"
        times[k] = _cli(["round", str(dataset / "scenes" / st), "--models", str(dataset / "models"),
                         "--config", str(cfg_path), "--out", str(out), *cam_args], env, work)
        rounds.append(json.loads((out / "summary.json").read_text()))

    if table1_only:
        extra = {"table": "rerun/resume", "bootstrap_s": t_boot, "round1_first_s": times[1],
                 "rerun_and_resume": "left out (SELFPOSE_BENCH_TABLE1_ONLY=1)"}
    else:
        extra = _rerun_and_resume(rounds, stages, times, t_boot, dataset, wd, cfg_path, cam_args, env,
                                  env_temporary_server, work)

    records = []
    for k, (st, r) in enumerate(zip(stages, rounds, strict=True), start=1):
        paper = PAPER_TABLE1.get(f"round {k}", (None, None))
        sp = r["split"] or {}  # None: the round ended before its split (too few labels), its reason recorded
        records.append({"table": 1, "round": k, "stage": st, "auc_no_finetune": r["test_auc_before"],
                        "auc_finetune": r["test_auc_after"], "acc2cm_no_finetune": r["test_acc_2cm_before"],
                        "acc2cm_finetune": r["test_acc_2cm_after"],
                        "icp_auc_no_finetune": r.get("test_icp_auc_before"), "icp_auc_finetune": r.get("test_icp_auc_after"),
                        "val_auc_no_finetune": r["val_auc_before"],
                        "val_auc_finetune": r["val_auc_after"], "n_train": sp.get("n_train"), "n_val": sp.get("n_val"),
                        "n_test": sp.get("n_test"), "n_test_unlabelled": sp.get("n_test_unlabelled"),
                        "block_order": "/".join(sp.get("block_order", [])), "test_labels": sp.get("test_labels"),
                        "figures_from": "test block", "promotion_decided_on": r.get("decided_on", "validation"),
                        "promoted": r["decision"]["promote"], "decision_reason": r["decision"].get("reason"),
                        "n_labelled": r.get("n_labelled"), "paper_no_finetune": paper[0],
                        "paper_finetune": paper[1], "round_s": times[k]})
    t2 = []
    for k, (st, r) in enumerate(zip(stages, rounds, strict=True), start=1):
        s = json.loads((Path(r["round_dir"]) / "annotations" / st / "summary.json").read_text())
        a = s["accuracy"] or {}
        row = {"table": 2, "round": k, "stage": st, "frames": s["frames_labelled"],
               "gt_targets": a.get("n_gt_instances"), "frames_per_min_2_7": s["frames_per_min_stages_2_7"],
               "label_auc": a.get("label_auc"), "median_add_mm": 1000 * (a.get("median_add_m") or float("nan")),
               "share_add_below_1cm": a.get("share_add_below_1cm"), "mean_box_iou": a.get("mean_box_iou"),
               "wrong_labels": a.get("n_wrong_labels")}
        row.update({f"s_{x['stage']}": x["seconds"] for x in s["stages"]})
        t2.append(row)
    choices = [{"table": "choices", "choice": c, "made_on": m} for c, m in CHOICES.items()]
    md = ("## Table 1: test-block AUC without / with fine-tuning (paper: 87.30 -> 95.76, 87.98 -> 95.75)\n\n"
          "Each stage split in contiguous blocks (train / validation / test); AUC and ADD < 2 cm from the test "
          "block, scored once per model against ground truth, frames the champion did not label included "
          "(n_test_unlabelled; a model finding nothing there counts a miss); icp_auc_*: the same test block with "
          "each pose refined by depth ICP; the promotion decided on the validation AUCs (val_auc_*).\n\n"
          + markdown(records, ["round", "stage", "n_train", "n_val", "n_test", "n_test_unlabelled", "block_order",
                               "auc_no_finetune", "auc_finetune", "paper_no_finetune", "paper_finetune",
                               "acc2cm_no_finetune", "acc2cm_finetune", "icp_auc_no_finetune", "icp_auc_finetune",
                               "val_auc_no_finetune", "val_auc_finetune",
                               "promotion_decided_on", "promoted", "n_labelled", "round_s"])
          + "\n\n## Choices and the split each was made on\n\n" + markdown(choices, ["choice", "made_on"])
          + "\n\n## Table 2: annotation seconds per stage (detector boxes from the champion)\n\n"
          + markdown(t2, list(t2[0].keys())[1:])
          + "\n\n## Re-run and resume\n\n" + markdown([extra], list(extra.keys())[1:])
          + f"\n\nconfig: {cfg_path.name}; camera poses: {cam or cfg.annotate.camera_poses}; simulation vs stages: light, object appearance (hue, saturation, "
            "specular, colour temperature), camera path and sensor noise differ (see configs).\n")
    name = "round" + ("_composite" if backgrounds is not None else "") + (f"_{cam}" if cam else "") \
        + (f"_seed{seed}" if seed is not None else "")
    write_results(name, records + t2 + [extra] + choices, md)
    print(md)


if __name__ == "__main__":
    main()
