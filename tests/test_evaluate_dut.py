"""The evaluation protocol on the 10 Hz DUT copy: CV's correct figures, the paper's printed row, cv-recent."""
import pytest

from inference.evaluation.evaluate import evaluate
from inference.types import PredictConfig
from osp_pyro.data import load, make_windows

CV_ED = [0.197, 0.419, 0.657, 0.904, 1.154]          # the original code's output on DUT
CV_RMSE = [0.271, 0.577, 0.902, 1.235, 1.573]
CV_RECENT10_ED = [0.155, 0.360, 0.592, 0.841, 1.099]


@pytest.fixture(scope="module")
def windows(tt_dut):
    return make_windows(load(tt_dut, "tt"))


def test_cv_correct_metrics(windows):
    df = evaluate(windows, ["cv"], progress=False)
    assert list(df["n"]) == [69909] * 5
    assert df["ed"].tolist() == pytest.approx(CV_ED, abs=0.002)
    assert df["rmse"].tolist() == pytest.approx(CV_RMSE, abs=0.002)


def test_cv_paper_compat_reproduces_table_1(windows, paper_tables):
    df = evaluate(windows, ["cv"], config=PredictConfig(paper_compat=True), progress=False)
    printed = paper_tables["table1"]["DUT"]["CV"]
    assert df["ed"].tolist() == pytest.approx(printed["ade"], abs=0.006)
    assert df["rmse"].tolist() == pytest.approx(printed["rmse"], abs=0.006)


def test_cv_recent_reproduces_the_original_figures(windows):
    df = evaluate(windows, ["cv-recent"], config=PredictConfig(options={"m": 10}), progress=False)
    assert df["ed"].tolist() == pytest.approx(CV_RECENT10_ED, abs=0.002)
