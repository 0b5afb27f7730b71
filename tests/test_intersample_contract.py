"""The sampled controller's O(dt) effects that the online torque proof leaves to the disturbance
class (README, "Guarantees") stay a small part of it on the motions the default chain returns
after slowing down for ordinary requests (near library entries, at their durations).  The
retimed and minimum-time motions of the fast chain do not, which is why it is not the default;
what a motion needs is proven by deformopt.feasibility.certify_sampled (tests/test_intersample.py)."""

from __future__ import annotations

import numpy as np
import pytest

from deformopt.retarget import FallbackKind, Retargeter, RetargetSettings
from deformopt.simulate import intersample_disturbance

SLOWED = {FallbackKind.SLOWER, FallbackKind.RETIME}


@pytest.mark.parametrize("name", ["planar3dof", "scara"])
def test_slowed_motions_keep_the_intersample_effect_within_the_stated_share(name):
    """Requests near library entries (start and goal moved by a few cm, seeded) until four are
    accepted after slowing down; on each, at 1 kHz with the description's gains, the measured
    intersample effect (the undisturbed closed loop's PD output, as an equivalent disturbance)
    is at most a tenth of the disturbance bound the motion was proven for (the README states at
    most 5 % for the library's motions)."""
    rt = Retargeter(name, settings=RetargetSettings(deadline=None))
    rng = np.random.default_rng(11)
    lib = rt.library
    slowed = []
    for i in rng.integers(0, len(lib), 120):
        entry = lib[int(i)]
        start, goal = np.array(entry.start, float), np.array(entry.goal, float)
        start[:2] += rng.normal(0.0, 0.03, 2)
        goal[:2] += rng.normal(0.0, 0.03, 2)
        try:
            res = rt(start, goal)
        except Exception:  # a moved state outside the workspace: not this test's concern
            continue
        if res.accepted and any(f.accepted and f.kind in SLOWED for f in res.fallbacks):
            slowed.append(res)
            if len(slowed) == 4:
                break
    assert len(slowed) >= 2, "too few slowed motions to test"
    for res in slowed:
        share = intersample_disturbance(res) / np.asarray(res.disturbance.bound, float)
        kinds = [f.kind.value for f in res.fallbacks if f.accepted]
        assert np.all(share <= 0.1), f"{name}: intersample effect {np.round(share, 3)} of delta after {kinds}"
