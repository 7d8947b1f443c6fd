"""The `pose` experiment's bookkeeping, without compiling its programs: a cell's statistics from a
stand-in program with known outputs (NEES with the pseudo-inverse, the gain over the best single
plane, MSE over the bound, the single-plane rates) against closed forms; the claim rows' verdicts
on hand-made cells; the figure from saved results. (The experiment's estimators are tested in
`tests/test_pose.py` and `tests/test_kcr_joint.py`; its quick run is in `hetero-h reproduce`.)
"""

from types import SimpleNamespace

import numpy as np
import pytest

from hetero_h import experiment as ex

pose = ex.load_experiment("pose")


def _stand_in(S, T, m, rot=0.01, single=(0.02, 0.04), e_val=0.1, fail=None, gross=None, nees_scale=None):
    dim = 6 + 3 * m
    cov = np.broadcast_to(np.diag(np.r_[np.ones(dim - 1), 1e-20]), (S, T, dim, dim)).copy()
    status = np.zeros((S, T), np.int32)
    if fail is not None:
        status[fail] = 4

    def program(scs, x, xp, sigma):
        assert x.shape == (S, T, m, 5, 2) and float(sigma) == 2.0
        e = np.full((S, T, dim), e_val)  # the last entry lies along cov's null direction: the
        # pseudo-inverse drops it (a plain inverse would give ~1e18)
        if nees_scale is not None:  # per scene: its errors scaled (its NEES by the square)
            e = e * np.asarray(nees_scale, float)[:, None, None]
        oracle = np.broadcast_to(np.asarray(single), (S, T, m))
        nees_rot = np.full((S, T), 3.0 * 1.2)
        rots = np.full((S, T), rot)
        if gross is not None:
            nees_rot[gross], rots[gross] = 100.0, 10 * rot
        return dict(rot=rots, t=np.full((S, T), 0.03), e=e, cov=cov, status=status, nees_rot=nees_rot,
                    ambiguous=nees_rot > 50, single_rot=np.where(np.arange(m) == 1, 0.5, oracle),
                    single_nees=np.full((S, T, m), 3.0), single_ambiguous=np.zeros((S, T, m), bool),
                    single_oracle=oracle)

    return program


def test_cell_statistics_equal_their_closed_forms():
    S, T, m, sigma = 3, 4, 2, 2.0
    dim = 5 + 3 * m
    scs = SimpleNamespace(x=np.zeros((S, m, 5, 2)), xp=np.zeros((S, m, 5, 2)))
    cfg = dict(scenes=S, trials=T)
    e_val = 0.1
    bound_tr = np.full(S, ((dim + 1) * e_val**2) / sigma**2)  # so that MSE / bound = 1 exactly
    # scene 1's translation direction: 2 px × 2° per px = 4° > WELL_CONDITIONED_DEG (ill-conditioned)
    t_std = np.radians([1.0, 2.0, 0.5])
    c = pose.cell(m, "weighted", sigma, scs, _stand_in(S, T, m, e_val=e_val, nees_scale=(1.0, 3.0, 1.0)), bound_tr,
                  t_std, cfg)
    assert c["failed"] == 0 and c["gross"] == 0.0
    assert c["nees_full_well"][0] == pytest.approx(e_val**2) and c["well_scenes"] == 2  # the 1e-20 direction is dropped
    assert c["nees_full_ill"][0] == pytest.approx(9 * e_val**2)
    assert c["nees_full"][0] == pytest.approx(e_val**2 * (1 + 9 + 1) / 3)
    assert c["sigma_break"] == pytest.approx([1.5, 3.0, 6.0])  # 3° / (2, 1, 0.5 ° per px)
    assert c["nees_rot"][0] == pytest.approx(1.2)
    assert c["gain"]["median"] == pytest.approx(0.01 / 0.02) and c["gain"]["max"] == pytest.approx(0.5)
    assert c["rms_rot_joint_deg"] == pytest.approx(np.rad2deg(0.01))
    assert c["rms_rot_best_single_deg"] == pytest.approx(np.rad2deg(0.02))
    assert c["mse_over_bound"]["mean"] == pytest.approx((1 + 9 + 1) / 3)
    assert c["single"]["wrong_pick"] == pytest.approx(0.5)  # plane 1 picks 0.5 rad, its nearest is 0.04
    assert c["single"]["nees_rot"][0] == pytest.approx(1.0)


def test_a_failed_draw_is_left_out_and_counted():
    S, T, m = 2, 3, 2
    scs = SimpleNamespace(x=np.zeros((S, m, 5, 2)), xp=np.zeros((S, m, 5, 2)))
    c = pose.cell(m, "ml", 2.0, scs, _stand_in(S, T, m, rot=0.01, fail=(0, 1)), np.ones(S), np.full(S, 0.01),
                  dict(scenes=S, trials=T))
    assert c["failed"] == 1 and np.isfinite(c["nees_full"][0]) and c["rms_rot_joint_deg"] == pytest.approx(np.rad2deg(0.01))


def _cell(m, method, sigma, nees, se=0.01, gain=0.5, eff=1.0, gross=0.0):
    return dict(m=m, method=method, sigma=sigma, rms_rot_joint_deg=0.1, rms_rot_best_single_deg=0.2, gross=gross, gross_flagged=0.0, ambiguous=0.0,
                nees_full_median=nees, mse_over_bound_all=dict(mean=eff, median=eff, se=0.002),
                gain=dict(median=gain, min=gain, max=gain), rms_t_joint_deg=1.0, nees_rot=(nees, se),
                nees_full=(nees, se), mse_over_bound=dict(mean=eff, median=eff, se=0.002),
                nees_full_well=(nees, se), nees_full_ill=(2 * nees, se), well_scenes=9, scenes=10,
                sigma_break=[1.0, 2.0, 3.0],
                single=dict(nees_rot=(1.0, 0.01), wrong_pick=0.0, ambiguous=0.0))


def test_claim_verdicts():
    cfg = dict(quick=False, m_values=[2], methods=["weighted", "ml"], sigmas=[0.5, 1.0, 2.0])
    good = [_cell(2, "weighted", 0.5, 1.0), _cell(2, "weighted", 1.0, 1.05, eff=1.015),
            _cell(2, "ml", 1.0, 1.0, eff=1.005), _cell(2, "weighted", 2.0, 1.3)]
    rows, table = pose.claims(dict(cells=good), cfg)
    verdicts = [r.holds for r in rows]
    assert verdicts[:5] == [True, None, True, True, True] and verdicts[5:] == [None, None]
    assert "(9 of 10 scenes)" in rows[0].measured and "m=2: 1.00 / 2.00 / 3.00" in rows[6].measured
    assert "m=2 weighted: 2" in rows[5].measured and "m=2 ml: none up to 2" in rows[5].measured
    assert table.count("\n") == 1 + len(good)
    bad = [_cell(2, "weighted", 1.0, 1.2, gross=0.002), _cell(2, "ml", 1.0, 1.0, gain=1.1, eff=1.02)]
    rows, _ = pose.claims(dict(cells=bad), cfg)
    assert [r.holds for r in rows[:5]] == [False, None, False, False, False]


def test_plot_from_saved_results(tmp_path):
    cells = [_cell(m, meth, s, 1.0) for m in (2, 4) for meth in ("weighted", "ml") for s in (0.5, 1.0)]
    paths = ex.plot_module(pose.__file__).plot(dict(cells=cells), {}, tmp_path)
    assert [p.name for p in paths] == ["pose.png"] and paths[0].stat().st_size > 10_000


def test_a_gross_draw_is_counted_and_left_out_of_the_nees_and_rms():
    S, T, m = 2, 5, 2
    scs = SimpleNamespace(x=np.zeros((S, m, 5, 2)), xp=np.zeros((S, m, 5, 2)))
    c = pose.cell(m, "weighted", 2.0, scs, _stand_in(S, T, m, gross=(1, 2)), np.ones(S), np.full(S, 0.01),
                  dict(scenes=S, trials=T))
    assert c["gross"] == pytest.approx(1 / (S * T)) and c["nees_rot"][0] == pytest.approx(1.2)
    assert c["gross_flagged"] == 1.0 and c["ambiguous"] == pytest.approx(1 / (S * T))
    assert c["rms_rot_joint_deg"] == pytest.approx(np.rad2deg(0.01))
    assert c["rms_rot_joint_all_deg"] == pytest.approx(np.rad2deg(0.01 * np.sqrt((S * T - 1 + 100) / (S * T))))
