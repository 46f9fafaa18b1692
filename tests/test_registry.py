"""Model registry on a real MLflow SQLite store: versions, champion alias, promotion."""

from __future__ import annotations

import math

import mlflow
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from selfpose import registry
from selfpose.split import split_train_test


def test_decide_promotion_refuses_a_worse_or_equal_model() -> None:
    assert not registry.decide_promotion(90.0, 89.0).promote
    assert not registry.decide_promotion(90.0, 90.0).promote
    assert not registry.decide_promotion(90.0, 90.5, min_gain=1.0).promote
    assert not registry.decide_promotion(90.0, math.nan).promote
    d = registry.decide_promotion(90.0, 91.0)
    assert d.promote and "90.00 -> 91.00" in d.reason
    assert registry.decide_promotion(None, 10.0).promote


@given(st.floats(0, 100), st.floats(0, 100))
def test_promotion_iff_strictly_better(champ: float, cand: float) -> None:
    assert registry.decide_promotion(champ, cand).promote == (cand > champ)


def test_checkpoint_register_and_alias_round_trip(mlflow_uri: str) -> None:
    registry.client()
    exp = mlflow.set_experiment("test-registry")
    run = registry.client().create_run(exp.experiment_id)
    ckpt = {"state_dict": {"w": torch.arange(4.0)}, "config": {"a": 1}}
    uri = registry.log_checkpoint(run.info.run_id, ckpt, "checkpoint")
    name = registry.model_name("pose", [1])
    assert name == "selfpose-pose-obj000001"
    before = registry.get_alias(name)  # the session's store may hold this model from other tests
    v1 = registry.register_version(name, uri, run.info.run_id)
    v2 = registry.register_version(name, uri, run.info.run_id)
    assert v2.version == v1.version + 1
    assert registry.get_alias(name) == before  # registering a version does not move the alias
    registry.set_alias(name, v1.version)
    champ = registry.get_alias(name)
    assert champ is not None and champ.version == v1.version
    loaded = registry.load_checkpoint(champ.source)
    assert torch.equal(loaded["state_dict"]["w"], ckpt["state_dict"]["w"])
    assert registry.get_alias("selfpose-pose-obj999999") is None


@pytest.mark.parametrize("n", [1, 2, 3, 10, 31])
def test_split_is_two_thirds_seeded_and_disjoint(n: int) -> None:
    keys = [("s", i) for i in range(n)]
    train, test = split_train_test(keys, seed=3)
    assert len(train) == round(n * 2 / 3) and not set(train) & set(test)
    assert sorted(train + test) == keys
    assert split_train_test(list(reversed(keys)), seed=3) == (train, test)
    if n >= 10:
        assert split_train_test(keys, seed=4) != (train, test)
