"""Model responses: closed forms against the independent ODE integration."""
import numpy as np
import pytest

from controller.models import SOPDT, ModelState, propagate, response, response_from_state, step_response
from conftest import integrate_sopdt

MODELS = [SOPDT(1, 1, 0.5, 0.1), SOPDT(-2, 20, 1.0, 0.07), SOPDT(0.7, 5, 1 - 1e-9, 0.33),
          SOPDT(1.5, 3, 0.0, 0.2), SOPDT(1, 2, 0.3, 0.1, 0.4), SOPDT(1, 2, 2.5, 0.1)]


@pytest.mark.parametrize("model", MODELS, ids=str)
def test_step_response_matches_integration(model):
    t = np.linspace(0, 8 * model.normalized().T, 300)
    c, _ = integrate_sopdt(model, [(0.0, 1.0)], t, 0.0)
    assert np.allclose(model.Kp * step_response(model.normalized(), t), c, atol=1e-9)


@pytest.mark.parametrize("model", MODELS, ids=str)
def test_record_response_both_paths_match_integration(model):
    n = model.normalized()
    h = n.T / 37.0                                    # dead time not a whole number of samples
    t = np.arange(400) * h
    rng = np.random.default_rng(5)
    m = np.repeat(rng.uniform(0, 1, 100), 4)          # 100 changes: the IIR path
    few = m.copy()
    few[40:] = few[40]                                # few changes: the superposition path
    for mv in (m, few):
        segs = [(t[i], mv[i]) for i in range(t.size) if i == 0 or mv[i] != mv[i - 1]]
        c_ref, _ = integrate_sopdt(model, segs, t, m0=0.3, c0=2.0)
        assert np.allclose(response(model, t, mv, m0=0.3, c0=2.0), c_ref, atol=1e-8)


@pytest.mark.parametrize("model", MODELS, ids=str)
def test_response_from_state_agrees_with_propagation(model):
    n = model.normalized()
    s0 = ModelState(0.2, 0.7)
    tu, u = np.array([0.0, 0.4, 1.3]) * n.T, np.array([1.0, 0.0, 0.55])
    tau = np.linspace(0, 3 * n.T, 50)
    y = response_from_state(model, s0, tau, tu, u)
    for k, tk in enumerate(tau):
        s = s0
        for j in range(len(tu)):
            end = tu[j + 1] if j + 1 < len(tu) else np.inf
            if tk > tu[j]:
                s = propagate(n, s, u[j], min(tk, end) - tu[j])
        ref = (1 - n.a) * s.x2 + n.a * s.x1
        assert y[k] == pytest.approx(ref, abs=1e-12)
