"""`normals inspect confidence`: the summary table against an independent numpy computation, and the CLI writing
its CSV and histogram."""
import numpy as np
import pandas as pd
import pytest

from stages.app import main
from stages.commands.inspect_confidence import noise_label, summarise_confidences


def test_summary_matches_numpy_per_noise_level():
    rng = np.random.default_rng(0)
    clean = pd.DataFrame({"noise": 0.0, "c_s": np.ones(50), "c_n": np.ones(50)})
    noisy = pd.DataFrame({"noise": 0.05, "c_s": rng.random(200), "c_n": rng.random(200)})
    table = summarise_confidences(pd.concat([noisy, clean], ignore_index=True))
    assert list(table.index) == ["s=0 (None)", "s=0.05 (0.6%)"]
    row = table.loc["s=0.05 (0.6%)"]
    for name in ("c_s", "c_n"):
        values = noisy[name].to_numpy()
        assert row[(name, "count")] == 200
        assert row[(name, "mean")] == pytest.approx(values.mean())
        assert row[(name, "std")] == pytest.approx(values.std())
        assert row[(name, "min")] == pytest.approx(values.min())
        assert row[(name, "q25")] == pytest.approx(np.quantile(values, 0.25))
        assert row[(name, "q95")] == pytest.approx(np.quantile(values, 0.95))
    assert (table.loc["s=0 (None)", ("c_s", "std")], table.loc["s=0 (None)", ("c_n", "mean")]) == (0.0, 1.0)


def test_noise_labels_name_pcpnet_columns():
    assert [noise_label(s) for s in (0.0, 0.01, 0.1, 0.02)] == ["s=0 (None)", "s=0.01 (0.12%)", "s=0.1 (1.2%)",
                                                                 "s=0.02"]


def test_inspect_confidence_writes_table_and_histogram(tmp_path, capsys):
    manifest = tmp_path / "tiny.yaml"
    manifest.write_text("datasets:\n  tiny:\n    kind: generated\n    points: 800\n    pidx: 20\n    train: [torus]\n"
                        "    test: [d20]\n    analytic: []\n    train_noise: [0.0, 0.1]\n")
    common = ["--manifest", str(manifest), "--dataset", "tiny", "--cache", str(tmp_path / "c")]
    assert main(["inspect", "confidence", *common, "--out", str(tmp_path / "rep")]) == 0
    out = capsys.readouterr().out
    assert "s=0.1 (1.2%)" in out and "1600 points of 2 training clouds" in out
    table = pd.read_csv(tmp_path / "rep" / "confidence_summary.csv", header=[0, 1], index_col=0)
    assert table.loc["s=0 (None)", ("c_s", "mean")] == 1.0 and table.loc["s=0.1 (1.2%)", ("c_s", "mean")] < 1.0
    assert (tmp_path / "rep" / "confidence_hist.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["inspect", "confidence", *common, "--shape", "torus800_noise_white_1.00e-01",
                 "--out", str(tmp_path / "rep")]) == 0
    assert "800 points of 1 training clouds" in capsys.readouterr().out
    assert (tmp_path / "rep" / "confidence_torus800_noise_white_1.00e-01_summary.csv").is_file()
    assert main(["inspect", "confidence", *common, "--store", "--shape", "torus800", "--json"]) == 0
    assert '"c_s"' in capsys.readouterr().out
    assert main(["inspect", "confidence", *common, "--shape", "d20800"]) == 2
    assert "has no training shape 'd20800'" in capsys.readouterr().err
