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
