"""Drug effects: published BIS values, hemodynamics, stimulation, BT/RR, noise."""

from __future__ import annotations

import numpy as np
import pytest

from vdmadrl.physiology.pd import (
    HemoConstants,
    Hemodynamics,
    SmoothedOU,
    StimulusEvents,
    body_temperature,
    bouillon_bis,
    eleveld_bis,
    greco_bis,
    opioid_blockade,
    ou_step,
    stimulus_intensity,
    ventilator_rr,
)
from vdmadrl.physiology.simulate import _stim_now


def test_bouillon_at_c50p_without_remifentanil_is_48_7():
    assert bouillon_bis(4.47, 0.0) == pytest.approx(48.7, abs=1e-12)  # E0/2 = 97.4/2
    assert bouillon_bis(0.0, 0.0) == pytest.approx(97.4)


def test_bouillon_shape():
    cep = np.linspace(0, 8, 81)
    bis = bouillon_bis(cep, np.zeros_like(cep))
    assert np.all(np.diff(bis) < 0)
    # remifentanil alone barely moves BIS (C50r 19.3): U = 4/19.3, 97.4/(1 + U^1.43)
    assert bouillon_bis(0.0, 4.0) == pytest.approx(97.4 / (1 + (4 / 19.3) ** 1.43))
    assert bouillon_bis(0.0, 4.0) > 85
    assert bouillon_bis(3.0, 4.0) < bouillon_bis(3.0, 0.0) - 4
    # β = 0 makes the Bouillon surface the Greco surface with β = 0
    np.testing.assert_allclose(
        bouillon_bis(cep, 3.0), greco_bis(cep, 3.0, c50p=4.47, c50r=19.3, gamma=1.43, beta=0.0,
                                          e0=97.4, emax=97.4))
    # arousal divides the potency: U/(1 + a) at a = 1 equals halving both concentrations
    assert bouillon_bis(4.0, 2.0, arousal=1.0) == pytest.approx(bouillon_bis(2.0, 1.0))
    # a positive β (synergy in Minto's form is negative U50 shift) changes mixed doses only
    assert bouillon_bis(4.0, 0.0, beta=0.5) == pytest.approx(bouillon_bis(4.0, 0.0))
    assert bouillon_bis(2.0, 8.0, beta=0.5) < bouillon_bis(2.0, 8.0)


def test_greco_synergy_and_eleveld():
    base = dict(c50p=4.0, c50r=10.0, gamma=2.0, e0=100.0, emax=100.0)
    assert greco_bis(2.0, 5.0, beta=1.0, **base) < greco_bis(2.0, 5.0, beta=0.0, **base)
    # what a least-squares fit may try: strong antagonism, steep surfaces, zero drug
    with np.errstate(all="raise"):
        wild = greco_bis(np.array([0.0, 3.0, 1e4]), np.array([0.0, 30.0, 0.0]), c50p=4.0,
                         c50r=10.0, gamma=60.0, beta=-5.0, e0=100.0, emax=100.0)
    np.testing.assert_allclose(wild, [100.0, 100.0, 0.0])  # U floored at 0; U^g -> fraction 1
    # Eleveld 2018: at Ce50 (3.08 ug/mL at 35 y) BIS is 93/2; Ce50 falls with age
    assert eleveld_bis(3.08, 35.0) == pytest.approx(46.5)
    assert eleveld_bis(3.0, 75.0) < eleveld_bis(3.0, 35.0)


def _hemo(n=3):
    ones = np.ones(n)
    return Hemodynamics(base_tpr=0.0163 * ones, base_sv=82.2 * ones, base_hr=56.1 * ones,
                        c50_tpr_prop=3.21 * ones, remi_tpr=ones, remi_hr=ones, remi_sv=ones,
                        age=np.array([35.0, 60.0, 80.0])[:n])


def test_su_awake_fixed_point_is_stationary_and_matches_published_baselines():
    h = _hemo()
    x = h.awake_state()
    z = np.zeros(3)
    np.testing.assert_allclose(h.derivative(x, z, z, np.ones(3)), 0.0, atol=1e-12)
    f = np.array([0.0, 0.3, 0.8])  # later in a case: part of the stress effect has gone
    np.testing.assert_allclose(h.derivative(h.awake_state(f), z, z, f), 0.0, atol=1e-12)
    assert HemoConstants().awake_ratio(0.0) == pytest.approx(1.0)
    mbp, hr = h.outputs(x, np.ones(3))
    # Su 2023: base MAP ~75 mmHg (0.0163 x 56.1 x 82.2), ~92 with the full TDE before
    # feedback; the feedback settles the awake fixed point in between.
    assert 0.0163 * 56.1 * 82.2 == pytest.approx(75.2, abs=0.1)
    assert 75 < mbp[0] < 92
    assert mbp[0] == pytest.approx(HemoConstants().awake_ratio() * 75.17, rel=1e-3)
    # drug-free, TDE gone: back to the base values
    x = h.awake_state()
    for _ in range(400):
        x = h.step(x, 30.0, z, z, z, z, z, z)
    mbp, hr = h.outputs(x, z)
    np.testing.assert_allclose(mbp, 75.17, rtol=2e-3)
    np.testing.assert_allclose(hr, 56.1, rtol=2e-3)


def test_su_drug_effects_have_the_published_directions():
    h = _hemo()
    x0 = h.awake_state()
    z, one = np.zeros(3), np.ones(3)

    def settle(cp, cr):
        x = x0.copy()
        for _ in range(240):  # 2 h
            x = h.step(x, 30.0, cp * one, cr * one, cp * one, cr * one, z, z)
        return h.outputs(x, z)

    map0, hr0 = settle(0.0, 0.0)
    map_p, hr_p = settle(3.0, 0.0)
    map_pr, hr_pr = settle(3.0, 3.0)
    assert np.all(map_p < map0 - 5)  # propofol lowers MAP (TPR and SV)
    assert np.all(hr_p > hr0)  # the baroreflex answers with a higher HR
    assert np.all(map_pr < map_p)  # remifentanil lowers MAP further
    assert np.all(hr_pr < hr_p - 2)  # and HR (E_remi,HR < 0 with propofol present)


def test_su_heun_30s_steps_match_1s_steps():
    h = _hemo()
    rng = np.random.default_rng(0)
    # a plasma profile: rise, plateau, change, sampled every second
    t = np.arange(0, 3600 + 1)
    cp = 3.0 * (1 - np.exp(-t / 120)) + 1.0 * (t > 1800) * (1 - np.exp(-(t - 1800) / 60))
    cr = 4.0 * (1 - np.exp(-t / 90))
    tde = np.exp(-0.067 / 60 * t)
    x1 = x30 = h.awake_state()
    for k in range(3600):
        x1 = h.step(x1, 1.0, cp[k] * np.ones(3), cr[k] * np.ones(3), cp[k + 1] * np.ones(3),
                    cr[k + 1] * np.ones(3), tde[k] * np.ones(3), tde[k + 1] * np.ones(3))
        if (k + 1) % 30 == 0:
            j = k + 1 - 30
            x30 = h.step(x30, 30.0, cp[j] * np.ones(3), cr[j] * np.ones(3), cp[k + 1] *
                         np.ones(3), cr[k + 1] * np.ones(3), tde[j] * np.ones(3),
                         tde[k + 1] * np.ones(3))
            m1, _ = h.outputs(x1, tde[k + 1] * np.ones(3))
            m30, _ = h.outputs(x30, tde[k + 1] * np.ones(3))
            assert np.abs(m1 - m30).max() < 0.5, (k, m1, m30)
    del rng


def _events():
    return StimulusEvents(onset_s=[[100.0, 500.0, 0.0]], duration_s=[[60.0, 1000.0, 0.0]],
                          amplitude=[[1.0, 0.4, 0.0]], tau_on_s=[[15.0, 300.0, 1.0]],
                          tau_off_s=[[150.0, 600.0, 1.0]])


def test_stimulus_intensity_shape_and_numba_twin():
    ev = _events()
    t = np.arange(0.0, 4000.0, 7.0)
    s = np.array([stimulus_intensity(ev, ti)[0] for ti in t])
    assert np.all(s[t <= 100] == 0)
    assert s.max() == pytest.approx(1 - np.exp(-4), rel=0.05)  # plateau of 60 s, τ 15 s
    assert s[np.searchsorted(t, 1400)] == pytest.approx(0.4 * (1 - np.exp(-3)), rel=0.05)
    assert s[-1] < 0.4 * np.exp(-2000 / 600) * 1.01
    out = np.empty(1)
    for ti, si in zip(t, s, strict=True):
        _stim_now(np.full(len(out), float(ti)), ev.onset_s, ev.duration_s, ev.amplitude, ev.tau_on_s,
                  ev.tau_off_s, out)
        assert out[0] == pytest.approx(si, abs=1e-12)
    with pytest.raises(ValueError, match="time constants"):
        StimulusEvents(onset_s=[[0.0]], duration_s=[[1.0]], amplitude=[[1.0]],
                       tau_on_s=[[0.0]], tau_off_s=[[1.0]])


def test_opioid_blockade():
    b = opioid_blockade(np.array([0.0, 2.0, 4.0, 8.0]), 2.0)
    assert b[0] == 0 and b[1] == pytest.approx(0.5) and np.all(np.diff(b) > 0) and b[-1] < 1


def test_body_temperature_and_ventilator():
    kw = dict(probe_on_s=np.array([600.0]), t_probe0=np.array([34.0]), t_eq=np.array([36.3]),
              tau_probe_s=np.array([300.0]), drift_per_h=np.array([0.2]))
    assert body_temperature(0.0, **kw)[0] == 34.0
    assert body_temperature(600.0 + 3600.0, **kw)[0] == pytest.approx(36.1, abs=1e-4)
    assert 34.0 < body_temperature(900.0, **kw)[0] < 36.3
    rr_kw = dict(on_s=np.array([300.0]), off_s=np.array([5000.0]),
                 change_s=np.array([[2000.0, np.inf]]), rr_set=np.array([[12.0, 14.0, 14.0]]))
    assert [ventilator_rr(t, **rr_kw)[0] for t in (0, 300, 1999, 2000, 4999, 5000)] == \
        [0.0, 12.0, 12.0, 14.0, 14.0, 0.0]


def test_ou_noise_statistics_do_not_depend_on_the_step():
    rng = np.random.default_rng(0)
    n, sd, tau = 40000, 3.0, 20.0
    x0 = sd * rng.standard_normal(n)
    a = x0.copy()
    for _ in range(30):
        a = ou_step(a, 1.0, tau, sd, rng.standard_normal(n))
    b = ou_step(x0, 30.0, tau, sd, rng.standard_normal(n))
    for x in (a, b):
        assert x.std() == pytest.approx(sd, rel=0.02)
        assert np.corrcoef(x0, x)[0, 1] == pytest.approx(np.exp(-30 / tau), abs=0.02)


@pytest.mark.parametrize("smooth_s", [15.0, 20.0, 0.0])  # 20 = tau: the degenerate formula
def test_smoothed_ou_matches_its_closed_form_at_any_step(smooth_s):
    rng = np.random.default_rng(1)
    n, sd, tau, lag = 60000, 4.0, 20.0, 30.0
    ou = SmoothedOU(np.full(n, sd), np.full(n, tau), np.full(n, smooth_s))
    x0, y0 = ou.stationary(rng.standard_normal((2, n)))
    x1, y1 = x0, y0
    step1 = ou.coefficients(1.0)
    for _ in range(int(lag)):  # 30 steps of 1 s against one step of 30 s
        x1, y1 = ou.step(x1, y1, step1, *rng.standard_normal((2, n)))
    x30, y30 = ou.step(x0, y0, ou.coefficients(lag), *rng.standard_normal((2, n)))
    shown_sd = sd * np.sqrt(tau / (tau + smooth_s))
    if smooth_s == 0.0:
        acf = np.exp(-lag / tau)
        np.testing.assert_array_equal(x0, y0)
    elif smooth_s == tau:
        acf = (1 + lag / tau) * np.exp(-lag / tau)
    else:
        acf = (tau * np.exp(-lag / tau) - smooth_s * np.exp(-lag / smooth_s)) / (tau - smooth_s)
    for x, y in ((x1, y1), (x30, y30)):
        assert x.std() == pytest.approx(sd, rel=0.02)
        assert y.std() == pytest.approx(shown_sd, rel=0.02)
        assert np.corrcoef(y0, y)[0, 1] == pytest.approx(acf, abs=0.015)
        assert np.corrcoef(x0, x)[0, 1] == pytest.approx(np.exp(-lag / tau), abs=0.015)
    if smooth_s:  # the smoothed noise changes less from one 30-s sample to the next
        assert np.std(y30 - y0) < 0.7 * np.std(x30 - x0)


def test_smoothed_ou_rejects_bad_parameters():
    with pytest.raises(ValueError, match="tau_s > 0"):
        SmoothedOU(4.0, 0.0, 15.0)
    with pytest.raises(ValueError, match="smooth_s >= 0"):
        SmoothedOU(4.0, 20.0, -1.0)
