"""The plan learner's evidence (controller.planlearn.PlanDecision.evidence) against
independent calls on the records it held out, and the model error beyond the noise
(controller.planlearn.model_error) against the plant's own model and known noise."""
import numpy as np

from controller.classes import Lags
from controller.models import SOPDT
from controller.planlearn import PlanLearner, model_error, noise_sd, prediction_error
from plant_sim.catalog import make_plant

RIGHT = Lags(1.0, (20.0, 10.0, 6.0), 2.0)             # the third-order plant's own model
WRONG = Lags(1.0, (24.0, 8.0, 5.0), 2.6)
SOPDT_MODEL = SOPDT(1.0, 25.0, 0.6, 0.2)


def _record(mvs, noise=0.0, seed=0, dt=0.1, m0=0.5):
    plant = make_plant("third-order")
    plant.reset(m0)
    rng = np.random.default_rng(seed)
    t, c = [], []
    for k, u in enumerate(mvs):
        t.append(k * dt), c.append(plant.pv + noise * rng.standard_normal())
        plant.step(dt, u)
    return np.array(t), np.array(mvs, dtype=float), np.array(c), m0


def _bang(lo=0.0, hi=1.0, final=0.65, **kw):
    return _record([0.5] * 20 + [hi] * 170 + [lo] * 60 + [final] * 800, **kw)


class _Fixed:
    def __init__(self, model):
        self.model, self.reason = model, "proposed"


def test_the_evidence_is_the_error_on_the_records_held_out():
    step = _record([0.5] * 20 + [0.55] * 1500, noise=0.001, seed=1)
    bang1, bang2 = _bang(noise=0.003, seed=2), _bang(noise=0.003, seed=3)
    proposals = iter([_Fixed(RIGHT), _Fixed(RIGHT), _Fixed(WRONG)])
    learner = PlanLearner(select=lambda records: next(proposals))
    assert learner.identified(step).evidence is None            # nothing adopted yet
    d = learner.learn(bang1, SOPDT_MODEL)
    assert d.model == RIGHT and d.evidence == model_error(RIGHT, [step])
    # A worse fit is not adopted; the model kept is judged on every record but its own.
    d = learner.learn(bang2, SOPDT_MODEL)
    assert d.model == RIGHT and "worse" in d.reason
    assert d.evidence == model_error(RIGHT, [step, bang2])
    # A record that starts moving teaches nothing: the evidence stays.
    assert learner.learn(bang2, SOPDT_MODEL, usable=False).evidence == d.evidence
    assert "evidence" not in d.to_dict()                  # the wire's fields unchanged


def test_a_model_adopted_with_nothing_held_out_has_no_evidence():
    learner = PlanLearner(select=lambda records: _Fixed(RIGHT))
    d = learner.learn(_bang(), SOPDT_MODEL)
    assert d.model == RIGHT and d.evidence is None
    # A model file's model is checked by the step test.
    step = _record([0.5] * 20 + [0.55] * 1500)
    filed = PlanLearner(select=lambda records: _Fixed(WRONG), model=WRONG)
    assert filed.identified(step).evidence == model_error(WRONG, [step])


def test_the_model_error_is_the_models_own_beyond_the_noise():
    sd = 0.02 * 0.15                        # 2 % of the 0.15 change
    noisy = [_bang(noise=sd, seed=s) for s in range(3)]
    clean = _bang()
    span = np.ptp(clean[2])
    # The noise estimate from the PV alone is the noise given.
    assert abs(noise_sd(noisy[0][2]) / sd - 1.0) < 0.1
    # The raw error of the plant's own model is the noise's; beyond it, nearly nothing.
    assert prediction_error(RIGHT, noisy) > 0.7 * sd / span
    assert model_error(RIGHT, noisy) < 0.2 * sd / span
    # A wrong model's error is found under the noise as it is without.
    assert abs(model_error(WRONG, noisy) / prediction_error(WRONG, [clean]) - 1.0) < 0.3
    # Noise-free it is the raw error (a smooth PV's second differences are ~0).
    assert abs(model_error(WRONG, [clean]) / prediction_error(WRONG, [clean]) - 1.0) < 0.01
