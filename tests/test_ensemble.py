"""Ensembles of fits: the mean forecast, scored by an independent NMSE loop; the mixture
likelihood; fit_ensemble's seeds; bad input."""

import dataclasses

import numpy as np
import pytest

import hybrid_ppl as hp


@pytest.fixture(scope="module")
def two_fits():
    """Two K=2 scalar AR-HMM fits with an input (seeds 4 and 5, 3 x 60 steps), the test data
    and the training data, from the generating model of two regimes around -1 and 1."""
    params = {"init_probs": np.array([0.5, 0.5]), "init_weights": np.array([-1.0, 1.0])
              .reshape(2, 1, 1), "init_cov": np.full((2, 1, 1), 0.1),
              "trans_probs": np.array([[0.9, 0.1], [0.1, 0.9]]),
              "dyn_weights": np.array([[[0.6, 0.3, -0.4]], [[0.8, -0.2, 0.2]]]),
              "dyn_cov": np.full((2, 1, 1), 0.01)}
    truth = hp.FitResult(spec=hp.ARHMM(2, 1, 1), params=params, history=np.zeros(1))
    act = np.random.default_rng(0).uniform(-1, 1, size=(5, 60, 1))
    _, obs, _ = truth.sample(0, 60, 5, act=act)
    ens = hp.fit_ensemble(hp.ARHMM(2, 1, 1), obs[:3], act[:3], members=2, seed=4, num_iters=20,
                          progress=False)
    return ens, obs[3:], act[3:], (obs[:3], act[:3])


def test_mean_forecast_against_a_plain_numpy_nmse(two_fits):
    ens, obs, act, _ = two_fits
    H = 3
    preds = [m.forecast(obs, act, horizon=H) for m in ens.members]
    assert not np.allclose(preds[0], preds[1])  # two different modes, or the test is empty
    mean = (preds[0] + preds[1]) / 2
    np.testing.assert_allclose(ens.forecast(obs, act, horizon=H), mean)
    got = ens.nmse(obs, act, horizons=[1, H])
    for h in (1, H):
        per_seq = []
        for n in range(obs.shape[0]):  # the protocol: forecast from t predicts x_{t+h}
            y, yhat = obs[n, h:], mean[n, :obs.shape[1] - h, h - 1]
            per_seq.append(np.sum((y - yhat) ** 2) / np.sum((y - y.mean(0)) ** 2))
        np.testing.assert_allclose(got[h], np.mean(per_seq), rtol=1e-10)


def test_periodic_columns_are_averaged_on_the_circle(two_fits):
    """A periodic box (an angle that wraps into [low, high)): each member's forecast wrapped,
    their mean the circular one (two members at low + eps and high - eps average to the
    wrap point, not to the middle of the box)."""
    ens, obs, act, _ = two_fits
    box = (np.array([-0.5]), np.array([0.5]), np.array([True]))
    preds = np.stack([m.forecast(obs, act, horizon=3, bounds=box) for m in ens.members])
    ok = ~np.isnan(preds)
    assert np.all((preds[ok] >= -0.5) & (preds[ok] < 0.5))
    angle = 2 * np.pi * (preds + 0.5)
    circ = -0.5 + np.mod(np.arctan2(np.sin(angle).mean(0), np.cos(angle).mean(0)),
                         2 * np.pi) / (2 * np.pi)
    got = ens.forecast(obs, act, horizon=3, bounds=box)
    assert np.nanmax(np.abs(circ - preds.mean(0))) > 0.1  # the circular mean matters here
    np.testing.assert_allclose(got, circ, atol=1e-12)


def test_the_specs_angles_are_averaged_on_the_circle():
    """Members of a spec with ``angles`` forecast an angle near pi from either side (one steps
    +0.15, the other -0.15 per step): each wraps into [-pi, pi), and their mean is the circular
    one (the angle itself) without any box, not the linear one (near 0 across the wrap)."""
    spec = hp.ARHMM(1, 1, 0, angles=(0,))

    def member(c):
        return hp.FitResult(spec=spec, history=np.zeros(1), params={
            "init_probs": np.ones(1), "init_weights": np.zeros((1, 1, 1)),
            "init_cov": np.ones((1, 1, 1)), "trans_probs": np.ones((1, 1)),
            "dyn_weights": np.array([[[0.0, 0.0, c]]]),  # the increment on [cos, sin, 1]
            "dyn_cov": np.full((1, 1, 1), 0.01)})

    ang = hp.Ensemble([member(0.15), member(-0.15)])
    x = np.mod(np.linspace(2.6, 3.7, 12) + np.pi, 2 * np.pi) - np.pi  # crosses pi
    obs = x[None, :, None]
    preds = np.stack([m.forecast(obs, horizon=2) for m in ang.members])
    ok = ~np.isnan(preds)
    assert np.all((preds[ok] >= -np.pi) & (preds[ok] < np.pi))
    got = ang.forecast(obs, horizon=2)
    assert np.nanmax(np.abs(got - preds.mean(0))) > 2  # the circular mean matters here
    for h in (1, 2):  # the circular mean of x + 0.15 h and x - 0.15 h is x
        np.testing.assert_allclose(np.mod(got[0, :-h, h - 1, 0] - x[:-h] + np.pi, 2 * np.pi)
                                   - np.pi, 0, atol=1e-9)


def test_one_member_is_the_fit_and_the_likelihood_is_the_mixtures(two_fits):
    ens, obs, act, _ = two_fits
    a, b = ens.members
    one = hp.Ensemble([a])
    np.testing.assert_allclose(one.forecast(obs, act, horizon=2), a.forecast(obs, act, horizon=2))
    assert one.nmse(obs, act, horizons=[2]) == a.nmse(obs, act, horizons=[2])
    la, lb = a.log_likelihood(obs, act), b.log_likelihood(obs, act)
    np.testing.assert_allclose(one.log_likelihood(obs, act), la)
    np.testing.assert_allclose(ens.log_likelihood(obs, act), np.logaddexp(la, lb) - np.log(2))
    assert ens.num_params == a.num_params + b.num_params and len(ens) == 2


def test_members_are_the_fits_of_consecutive_seeds(two_fits):
    ens, _, _, (obs, act) = two_fits
    second = ens.members[0].spec.fit(obs, act, seed=5, num_iters=20, progress=False)
    np.testing.assert_allclose(ens.members[1].history, second.history)
    assert ens.members[0].objective != ens.members[1].objective


def test_bad_input_raises_value_error(two_fits):
    ens, obs, act, _ = two_fits
    a = ens.members[0]
    other = dataclasses.replace(a, spec=hp.ARHMM(2, 2, 1))
    for members, arg in (([], "members"), ([a, "fit"], "members"), ([a, other], "members")):
        with pytest.raises(ValueError, match=arg):
            hp.Ensemble(members)
    with pytest.raises(ValueError, match="members"):
        hp.fit_ensemble(a.spec, obs, act, members=0)
    with pytest.raises(ValueError, match="restarts"):
        hp.fit_ensemble(a.spec, obs, act, members=2, restarts=3)
    with pytest.raises(ValueError, match="horizons"):
        ens.nmse(obs, act, horizons=[2.5])
