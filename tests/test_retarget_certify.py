"""retarget with RetargetSettings(certify=True): only motions that certify_sampled proves for the
sampled controller (intersample effect included) are returned; a refuted one is a failed attempt."""

from __future__ import annotations

import numpy as np
import pytest

from deformopt.errors import InputError
from deformopt.feasibility import CertificateStatus, certify_sampled
from deformopt.retarget import Retargeter, RetargetSettings

START = np.array([0.8, 0.3])
GOAL = np.array([-0.2864, 0.4857])  # its fast-chain motion at 100 Hz is a retiming that the certificate refutes


def test_certify_needs_no_deadline():
    with pytest.raises(InputError, match="deadline=None"):
        RetargetSettings(certify=True)
    rt = Retargeter("scara", settings=RetargetSettings(certify=True, deadline=None))
    with pytest.raises(InputError, match="without a deadline"):
        rt(START, GOAL, deadline=0.01)


def test_a_refuted_retiming_falls_back_on_the_proven_uniform_motion():
    """At 100 Hz the fast chain's retimed motion is refuted; with certify the chain records the
    refutation and returns the duration search's own (uniformly slowed) motion, which the
    certificate proves, and which certify_sampled proves again."""
    fast = dict(rate_hz=100.0, deadline=None)
    plain_rt = Retargeter("scara", settings=RetargetSettings.fast(**fast))
    plain = plain_rt(START, GOAL)
    assert plain.accepted and plain.certificate is None
    assert certify_sampled(plain, plain_rt).status is CertificateStatus.REFUTED
    rt = Retargeter(plain_rt.library, settings=RetargetSettings.fast(**fast, certify=True))
    res = rt(START, GOAL)
    assert res.accepted and res.certificate is not None and res.certificate.status is CertificateStatus.PROVEN
    assert res.duration > plain.duration  # slower than the refuted retiming
    refuted = [f for f in res.fallbacks if "not certified for the sampled controller (refuted)" in f.detail]
    assert refuted and not any(f.accepted for f in refuted)
    assert certify_sampled(res, rt).status is CertificateStatus.PROVEN
    assert res.to_dict()["certificate"] == "proven"


def test_certify_on_the_default_chain_at_1_khz():
    """An ordinary request on the default chain at 1 kHz: accepted directly and proven."""
    rt = Retargeter("planar3dof", settings=RetargetSettings(certify=True, deadline=None))
    res = rt(np.array([0.0, 0.30, np.pi / 4]), np.array([-0.23, 0.56, 0.64]))
    assert res.accepted and res.certificate.status is CertificateStatus.PROVEN
    assert res.certificate.eta_bar.shape == (3,) and np.all(res.certificate.eta_bar > 0)


def test_cli_certify(capsys):
    import json

    from deformopt.cli import main

    code = main(["retarget", "scara", "--start", "0.8,0.3", "--goal", "0.2,0.85", "--certify", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["accepted"] and out["certificate"] == "proven"
    assert main(["retarget", "scara", "--goal", "0.2,0.85", "--certify", "--deadline", "10"]) == 2
    assert "drop --deadline" in capsys.readouterr().err
