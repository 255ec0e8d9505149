"""gvx-render-check's --differential FIRST:COUNT: a range that names no seed is bad usage, not a
check that passed."""

from conftest import run, tool


def test_seed_ranges_that_wrap_or_are_not_numbers_are_refused():
    # "-1:5" was read as 4294967295:5 and "4294967295:2" wrapped past the last seed: the loop ran
    # no seed and printed "all differential checks passed", exit 0.
    for bad in ("-1:5", "4294967295:2", "4294967200:100", "1:0", "+1:2", "1:2x", " 1:1", "1:",
                ":3", "1", "12345678901:1"):
        p = run([tool("gvx-render-check"), "--differential", bad], check=False)
        assert p.returncode == 2, (bad, p.returncode, p.stdout, p.stderr)
        assert "FIRST:COUNT" in p.stderr and "passed" not in p.stdout, (bad, p.stderr)


def test_a_seed_range_runs_its_seeds():
    p = run([tool("gvx-render-check"), "--differential", "3:1"])
    assert "seeds 3..3" in p.stdout and "all differential checks passed" in p.stdout, p.stdout
    assert " 0 level-0" not in p.stdout, p.stdout
