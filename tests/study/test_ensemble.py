"""The Ensemble baseline averages its members' outputs."""

from __future__ import annotations

import pytest
import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.motion import MotionLoader, evaluate, load_samples, parse_data_spec
from mergekit_dpt.motion.model import preset
from mergekit_dpt.study import Ensemble
from tests.motion.builders import line_batch, randomised


def test_outputs_are_the_mean_of_the_members() -> None:
    a, b = randomised(preset("tiny"), seed=1), randomised(preset("tiny"), seed=2)
    batch = line_batch(B=3, A=4)
    with torch.no_grad():
        out, oa, ob = Ensemble([a, b]).eval()(batch), a(batch), b(batch)
    torch.testing.assert_close(out.plan, (oa.plan + ob.plan) / 2)
    torch.testing.assert_close(out.pred, (oa.pred + ob.pred) / 2)
    with torch.no_grad():
        weighted = Ensemble([a, b], [0.25, 0.75]).eval()(batch)
    torch.testing.assert_close(weighted.plan, 0.25 * oa.plan + 0.75 * ob.plan)


def test_an_ensemble_of_one_model_twice_is_that_model() -> None:
    a = randomised(preset("tiny"), seed=1)
    loader = MotionLoader(load_samples(parse_data_spec("synthetic:100", max_neighbours=4))["test"], 8)
    assert evaluate(Ensemble([a, a]), loader) == evaluate(a, loader)


def test_bad_members_or_weights() -> None:
    a = randomised(preset("tiny"))
    with pytest.raises(ParameterError, match="at least two"):
        Ensemble([a])
    with pytest.raises(ParameterError, match="summing to 1"):
        Ensemble([a, a], [0.5, 0.6])
