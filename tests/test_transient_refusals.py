"""Parameters with transients go only to methods whose model has them: every other one refuses them before any
work (it would predict another model than the file's without a word)."""
import pytest

import inference
from inference.cli.main import main
from inference.evaluation.methods import METHODS, check_model_parts
from osp_pyro.data import make_windows
from osp_pyro.params import OSPParams
from osp_pyro.simulate import simulate_scene

pytestmark = pytest.mark.usefixtures("one_thread")

WITH = OSPParams(sigma_v=0.01, sigma_x=0.02, velocity_scales=(1.0, 3.0), scale_probs=(0.4, 0.6),
                 class_transient_scales=(0.03, 0.12), class_transient_rhos=(0.6, 0.95))
BLIND = sorted(m for m, d in METHODS.items() if d.needs_params and not d.transients)


def test_methods_without_transients_refuse_parameters_with_them():
    assert {"osp", "osp-av", "osp-no-vehicles", "osp-csis"} == {m for m, d in METHODS.items() if d.transients}
    for m in BLIND:
        with pytest.raises(ValueError, match=f"method\\(s\\) {m}: the model has no transients"):
            check_model_parts(m, {"transients"})
        check_model_parts(m, ())                          # no optional part: nothing to refuse
    check_model_parts(["osp", "cv-gauss"], {"transients"})   # the sampler has them; a baseline takes no parameters
    with pytest.raises(ValueError, match=r"osp \(--paper-compat\)"):
        check_model_parts("osp", {"transients"}, paper_compat=True)   # the original code's sampler has none


def test_predict_refuses_a_method_without_transients_before_any_work():
    scene = simulate_scene(n_clips=1, pedestrians_per_clip=2, clip_seconds=12.0, track_seconds=(8.5, 10.0), seed=1)
    w = make_windows(scene.table)
    with pytest.raises(ValueError, match="osp-smc: the model has no transients"):
        inference.predict("osp-smc", w, WITH.replace(dt=w.dt))


@pytest.mark.parametrize("option, part", [('{"transient": "class"}', "transients"),
                                          ('{"free_steps": "damped"}', "damped free steps")])
def test_evaluate_exits_2_before_any_fit_when_the_folds_would_have_a_part_the_method_lacks(tmp_path, capsys, tt_dut,
                                                                                         option, part):
    """cv:4 with a fit option osp-guide's model lacks (transients, damped free steps): refused before the folds are
    fitted (no fit line)."""
    code = main(["evaluate", "--data", str(tt_dut), "--format", "tt", "--method", "osp,osp-guide",
                 "--params", "cv:4", "--fit-options", option, "--no-progress", "--out", str(tmp_path / "r.csv")])
    out = capsys.readouterr()
    assert code == 2 and f"osp-guide: the model has no {part}" in out.err
    assert "fitting" not in out.out + out.err and not (tmp_path / "r.csv").exists()


def test_evaluate_exits_2_on_a_transient_file_for_osp_smc(tmp_path, capsys, tt_dut):
    path = tmp_path / "p.json"
    path.write_text(WITH.to_json())
    code = main(["evaluate", "--data", str(tt_dut / "intersection_05.txt"), "--format", "tt", "--method", "osp-smc",
                 "--params", str(path), "--no-progress", "--out", str(tmp_path / "r.csv")])
    assert code == 2 and "osp-smc: the model has no transients" in capsys.readouterr().err


def test_every_entry_refuses_a_method_without_its_parameters_in_the_registry():
    """One check (``get_predictor``) behind ``inference.predict``, ``forecast_batches`` and ``run_method``: a method
    that needs parameters and got none, or got a file with parts its model lacks, is refused before any work; a
    baseline is called without parameters."""
    from inference.evaluation.evaluate import run_method
    from inference.evaluation.methods import get_predictor
    from inference.prediction.forecast import forecast_batches
    from inference.types import PredictConfig
    scene = simulate_scene(n_clips=1, pedestrians_per_clip=2, clip_seconds=12.0, track_seconds=(8.5, 10.0), seed=1)
    w = make_windows(scene.table)
    for call in (lambda: inference.predict("osp", w), lambda: next(iter(forecast_batches(w, None, "osp"))),
                 lambda: run_method("osp", w, None, PredictConfig(), progress=False)):
        with pytest.raises(ValueError, match="method 'osp' needs parameters"):
            call()
    with pytest.raises(ValueError, match="osp-guide: the model has no transients"):
        run_method("osp-guide", w, WITH.replace(dt=w.dt), PredictConfig(), progress=False)
    assert get_predictor("cv", PredictConfig(), WITH)[2] is None
    assert get_predictor("osp", PredictConfig(), WITH)[2] is WITH
