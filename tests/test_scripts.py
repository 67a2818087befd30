"""The maintainer scripts' pure parts."""

import pytest


def _write_log(path, rows) -> None:
    lines = ["step,loss,seconds,val_recall_at_1,val_recall_at_1pct"]
    lines += [f"{s},0.5,{s}.0,{r if r is not None else ''},{'' if r is None else 0.9}" for s, r in rows]
    path.write_text("\n".join(lines) + "\n")


def test_val_curves_reads_only_validated_steps_and_refuses_mismatched_steps(tmp_path, capsys) -> None:
    from scripts.val_curves import main, val_points

    a, b, c = tmp_path / "a.csv", tmp_path / "b.csv", tmp_path / "c.csv"
    _write_log(a, [(1, None), (2, 0.25), (3, None), (4, 0.5)])
    _write_log(b, [(2, 0.75), (4, 0.625)])
    _write_log(c, [(2, 0.75), (3, 0.625)])
    assert val_points(a) == ([2, 4], [0.25, 0.5])
    png = tmp_path / "v.png"
    main(["--log", f"a={a}", "--log", f"b={b}", "--png", str(png)])
    assert png.stat().st_size > 0
    assert "4: 0.625" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="validated at steps"):
        main(["--log", f"a={a}", "--log", f"c={c}", "--png", str(png)])
    with pytest.raises(SystemExit, match="LABEL=CSV"):
        main(["--log", str(a), "--png", str(png)])


@pytest.mark.parametrize("half", [False, True])
def test_add_azimuth_spectrum_copies_the_weights_and_changes_only_the_descriptor(tmp_path, capsys, half):
    import numpy as np
    import torch

    from model.checkpoint import load_model, save_checkpoint
    from scripts.add_azimuth_spectrum import main
    from tests.service_util import make_checkpoint

    source = make_checkpoint(tmp_path / "plain.pt")
    if half:
        plain = load_model(source)
        save_checkpoint(source, plain.net, plain.spec, plain.meta, half=True)
    out = tmp_path / "spectral.pt"
    main([str(source), "--bins", "4", "--weight", "3", "--out", str(out)])
    before, after = load_model(source), load_model(out)
    assert after.config.azimuth_spectrum_bins == 4 and after.config.azimuth_spectrum_weight == 3.0
    assert after.version == f"{before.version}+spectrum4w3" and after.checksum != before.checksum
    assert after.meta["azimuth_spectrum"]["source_sha256"] == before.checksum
    stored = torch.load(out, weights_only=True)
    assert stored["weights_dtype"] == ("float16" if half else "float32")
    for key, value in before.net.state_dict().items():
        torch.testing.assert_close(after.net.state_dict()[key], value, rtol=0, atol=0)
    images = np.random.default_rng(0).uniform(-1, 40, (2, *before.spec.shape)).astype(np.float32)
    (d_before, f_before), (d_after, f_after) = before.encode(images), after.encode(images)
    np.testing.assert_array_equal(f_after, f_before)  # the same network ...
    assert d_after.shape == (2, before.config.output_dim + 16 * 4)  # ... a longer descriptor
    np.testing.assert_allclose(d_after[:, :before.config.output_dim] * 2.0, d_before, atol=1e-6)  # sqrt(1+3)
    assert '"descriptor_dim": 96' in capsys.readouterr().out
    with pytest.raises(SystemExit, match="invalid spectrum settings"):
        main([str(source), "--bins", "40", "--weight", "3", "--out", str(tmp_path / "x.pt")])
