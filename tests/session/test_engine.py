"""The engine: its shortcuts agree with the model's own posterior; coactive targets."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from prefopt.exceptions import InputDataError
from prefopt.session.config import load_config
from prefopt.session.engine import Engine, coactive_target, trial_seed
from prefopt.session.service import SessionService


def _session(tmp_path: Path, config: str, n: int) -> tuple[SessionService, int]:
    svc = SessionService(tmp_path / "s.db")
    sid = svc.new_session(config, "S01")["session"]
    for k in range(n):
        t = svc.open_trial(sid)
        ans = {"kind": "preference", "winner": k % 2} if t["pairs"] else {"kind": "continue"}
        svc.answer(sid, t["trial"], ans, f"k{k}")
    return svc, sid


@pytest.mark.parametrize("config", ["cospar-2d", "exo-gait"])
def test_recommendation_equals_the_model_posterior(tmp_path: Path, config: str):
    svc, sid = _session(tmp_path, config, 12)
    rec = svc.recommendation(sid)
    model = svc.model_at(sid)
    post = model.posterior(torch.tensor([rec["point"]], dtype=torch.float64))
    assert rec["mean"] == pytest.approx(float(post.mean), rel=1e-9, abs=1e-15)
    assert rec["std"] == pytest.approx(float(post.variance.sqrt()), rel=1e-9)
    # and it is the argmax of the posterior mean over the candidates
    engine = Engine(svc.config(sid))
    state = svc._get(sid).state
    X = engine.candidates(state.active)
    mean = model.posterior(X).mean.reshape(-1)
    assert float(mean.max()) == pytest.approx(rec["mean"], rel=1e-9, abs=1e-15)
    svc.close()


def test_model_chain_equals_a_cold_rebuild_up_to_solver_tolerance(tmp_path: Path):
    svc, sid = _session(tmp_path, "exo-gait", 10)
    warm = svc.model_at(sid)
    cold = Engine(svc.config(sid))._model(
        warm.datapoints,
        warm.comparisons.tolist(),
        warm.weights.tolist(),
        warm.kinds.tolist(),
        None,
    )
    X = warm.datapoints[1:]
    diff = (warm.posterior(X).mean - cold.posterior(X).mean).abs().max()
    assert float(diff) < 1e-6 * float(cold.posterior(X).mean.abs().max() + 1e-12)
    svc.close()


def test_coactive_target_moves_one_parameter_by_grid_steps():
    cfg = load_config("exo-gait")
    x = [0.2] * 6
    p = cfg.parameter("pelvis_roll")  # 5..10 deg, step 1: normalized step 0.2
    out = coactive_target(cfg, x, {"parameter": "pelvis_roll", "direction": "more", "size": "lot"})
    assert out[4] == pytest.approx(0.2 + 3 * p.step / (p.upper - p.lower))
    assert out[:4] == x[:4] and out[5] == x[5]
    top = coactive_target(
        cfg, [0.8] * 6, {"parameter": "pelvis_roll", "direction": "more", "size": "lot"}
    )
    assert top[4] == pytest.approx(1.0)  # a lot, clipped at the bound
    val = coactive_target(cfg, x, {"parameter": "step_width", "value": 0.27})
    assert val[2] == pytest.approx((0.27 - 0.25) / 0.05)
    with pytest.raises(InputDataError, match="upper bound"):
        coactive_target(cfg, [1.0] * 6, {"parameter": "pelvis_roll", "direction": "more"})
    with pytest.raises(InputDataError, match="unknown parameter"):
        coactive_target(cfg, x, {"parameter": "speed", "direction": "more"})
    with pytest.raises(InputDataError, match="direction"):
        coactive_target(cfg, x, {"parameter": "pelvis_roll", "direction": "up"})


def test_trial_seeds_differ_by_trial_and_session_seed():
    seeds = {trial_seed(s, t) for s in range(3) for t in range(1, 50)}
    assert len(seeds) == 3 * 49


@pytest.mark.parametrize("config", ["cospar-2d", "exo-gait"])
def test_deep_undo_past_checkpoints_replays_bit_for_bit(
    tmp_path: Path, config: str, monkeypatch: pytest.MonkeyPatch
):
    import prefopt.session.chain as chain_module
    from prefopt.session.replay import replay_session

    monkeypatch.setattr(chain_module, "_CHECKPOINT", 3)
    monkeypatch.setattr(chain_module, "_ANCHORS_KEPT", 1)
    svc, sid = _session(tmp_path, config, 10)
    undone = [svc.undo(sid)["undone"] for _ in range(7)]
    svc.restore(sid, undone[-1])
    for k in range(3):
        t = svc.open_trial(sid)
        ans = {"kind": "preference", "winner": 1} if t["pairs"] else {"kind": "continue"}
        svc.answer(sid, t["trial"], ans, f"again{k}")
    chain = svc._get(sid).engine._chain
    assert sum(link.model is not None for link in chain) <= 2  # the tail and the one before
    assert len(svc._get(sid).engine._anchors) == 1  # older checkpoints were refitted
    assert replay_session(SessionService(tmp_path / "s.db"), sid)["identical"]
    svc.close()
