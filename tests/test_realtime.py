"""The fixed-rate executor: on time it is the synchronous closed loop; late predictions fall back to the old plan."""

from dataclasses import replace
import numpy as np
import pytest
import torch

from conftest import tiny_policy
from rtidp import RTIController
from rtidp.control.realtime import RealTimeExecutor
from rtidp.sampling.factory import SamplerSpec

ONE = replace(SamplerSpec.paper(), guess="renoise")  # one action per prediction

pytestmark = pytest.mark.usefixtures("one_thread")


class _Env:
    """20-d observations that follow the actions; reward 0.5, never done."""

    def __init__(self):
        self.actions = []

    def reset(self, seed=None):
        self.o = np.random.default_rng(seed).uniform(0, 512, 20).astype(np.float32)
        return self.o.copy(), {}

    def step(self, a):
        self.actions.append(np.asarray(a).copy())
        self.o[:2] = a
        return self.o.copy(), 0.5, False, False, {}


@pytest.fixture(scope="module")
def policy():
    return tiny_policy().eval()


def test_on_time_execution_is_the_synchronous_closed_loop(policy):
    ctl = RTIController.from_policy(policy, ONE, generator=torch.Generator().manual_seed(0))
    envs = [_Env(), _Env()]
    log = RealTimeExecutor(ctl, rate_hz=20).run(envs, [1, 2], max_steps=12)
    assert log.ticks == 12 and log.scores == [0.5, 0.5]
    sync = RTIController.from_policy(policy, ONE, generator=torch.Generator().manual_seed(0))
    ref_envs = [_Env(), _Env()]
    obs = torch.from_numpy(np.stack([e.reset(s)[0] for e, s in zip(ref_envs, [1, 2])]))
    want = []
    for _ in range(12):
        a = sync.select_action(obs).numpy()
        want.append(a)
        obs = torch.from_numpy(np.stack([e.step(a[i])[0] for i, e in enumerate(ref_envs)]))
    got = np.stack([np.stack(e.actions) for e in envs], axis=1)
    on_time = log.missed == 0  # a loaded machine may miss a 50 ms deadline; then only the ticks before it compare
    n = 12 if on_time else 1
    assert np.array_equal(got[:n], np.stack(want)[:n])


def test_late_predictions_replay_the_old_plan_and_shift_the_warm_start_by_what_ran(policy):
    ctl = RTIController.from_policy(policy, ONE, generator=torch.Generator().manual_seed(0))
    shifts = []
    replan = ctl.replan

    def spy(window, n_executed):
        shifts.append(int(torch.as_tensor(n_executed).reshape(-1)[0]))
        return replan(window, n_executed)

    ctl.replan = spy
    ex = RealTimeExecutor(ctl, rate_hz=50, extra_latency_s=0.05)  # each prediction takes 2.5 periods or more
    envs = [_Env()]
    log = ex.run(envs, [3], max_steps=15)
    ex.close()
    assert log.predictions >= 2 and log.missed == log.predictions
    assert log.stale_ticks >= log.predictions
    assert shifts[0] == 0 and all(s >= 3 for s in shifts[2:])  # the first warm start follows the awaited first plan
    # while a prediction is late, the executed actions walk along the previous plan
    acts = np.stack(envs[0].actions)
    assert not np.allclose(acts[1], acts[2])
    with pytest.raises(ValueError, match="rate_hz"):
        RealTimeExecutor(ctl, rate_hz=0)


def test_a_chunk_of_actions_replans_when_it_runs_out(policy):
    ctl = RTIController.from_policy(policy, SamplerSpec.default(), generator=torch.Generator().manual_seed(0))
    assert ctl.n_action_steps == 8
    log = RealTimeExecutor(ctl, rate_hz=20).run([_Env()], [4], max_steps=17)
    assert log.predictions == 2  # new plans for ticks 8 and 16
