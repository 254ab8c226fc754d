"""The method registry: an option no requested method reads is an error, and every option a predictor reads
is declared."""
import re
from pathlib import Path

import pytest
import torch

import inference
from inference.evaluation.evaluate import evaluate
from inference.evaluation.methods import METHODS, check_options
from inference.types import PredictConfig
from osp_pyro.simulate import embedded_scene
from osp_pyro.data import make_windows

pytestmark = pytest.mark.usefixtures("one_thread")


def test_unknown_option_is_an_error_naming_it():
    windows = make_windows(embedded_scene().table)
    with pytest.raises(ValueError, match=r"velocity_spread.*none of the methods \['cv', 'osp'\]"):
        evaluate(windows, ["cv", "osp"], embedded_scene().params, PredictConfig(options={"velocity_spread": 0}),
                 progress=False)
    with pytest.raises(ValueError, match=r"\['m'\].*none of the methods \['osp'\]"):
        check_options(["osp"], {"m": 10})                # cv-recent's option, but cv-recent is not requested
    check_options(["cv-recent", "osp"], {"m": 10, "forward": "sample"})
    with pytest.raises(ValueError, match="unknown method"):
        check_options(["osp-typo"], {})


def test_every_option_a_predictor_reads_is_declared():
    """Scan each predictor module for ``options.get("key"`` / ``opt(s).get("key"``: each key is declared for
    a method of that module (so check_options never rejects a real option). The samplers read their options in
    one place of their subpackage (``inference.sampling.context``): scan the subpackage."""
    root = Path(inference.__file__).parent
    for module in {t.split(":")[0] for t, *_ in METHODS.values()}:
        prefix = "inference.sampling" if module.startswith("inference.sampling.") else module
        files = sorted((root.parent / "inference/sampling").glob("*.py")) if prefix == "inference.sampling" \
            else [root.parent / (module.replace(".", "/") + ".py")]
        read = set(re.findall(r"\b(?:options|opts?)\.get\(\"(\w+)\"", "".join(f.read_text() for f in files)))
        sep = "." if prefix == "inference.sampling" else ":"
        declared = set().union(*(keys for t, _, _, keys in METHODS.values() if t.startswith(prefix + sep)))
        assert read, module
        assert read <= declared, (module, read - declared)


def test_collapsed_weights_are_reported(capsys):
    """With the q = 1 proposal alone (``refine_fraction`` 0), the embedded scene's strong yielding collapses some
    windows' weights: the count is reported, and it is the number of windows whose ESS is below 5 % of K."""
    from inference.evaluation.evaluate import run_method
    from inference.sampling import predict_osp
    scene = embedded_scene()
    windows = make_windows(scene.table)
    windows = windows.select(torch.arange(0, len(windows), 8))
    config = PredictConfig(n_samples=100, options={"refine_fraction": 0.0})
    n_low = int((predict_osp(windows, scene.params, config).ess < 5.0).sum())
    assert n_low > 0
    res = run_method("osp", windows, scene.params, config, chunk_size=50, progress=False)
    assert res.info["collapsed"] == n_low
    assert f"weights collapsed (ESS below the collapse fraction of K) in {n_low} of {len(windows)}" \
        in capsys.readouterr().err


def test_predict_cli_passes_the_method_options(tmp_path, capsys):
    """``osp-pyro predict --options``: the q = 1 proposal alone (``refine_fraction`` 0) leaves more collapsed
    windows on the embedded scene than the default; an option the method does not read is an error naming it."""
    from inference.cli.main import main

    def collapsed(*extra):
        assert main(["predict", "--out", str(tmp_path / "p.parquet"), *extra]) == 0
        return int(re.search(r"collapsed \(ESS below 5 % of K\) in (\d+)", capsys.readouterr().out).group(1))

    alone, refined = collapsed("--options", '{"refine_fraction": 0}'), collapsed()
    assert refined < alone
    assert main(["predict", "--options", '{"velocity_spread": 1}', "--out", str(tmp_path / "q.csv")]) == 2
    assert "velocity_spread" in capsys.readouterr().err
