"""Run folders are never shared."""

from experiments.runs import make_run_dir


def test_run_dirs_are_new_folders(tmp_path):
    dirs = [make_run_dir(tmp_path / "runs", "sweep") for _ in range(3)]
    assert len(set(dirs)) == 3 and all(d.is_dir() and not any(d.iterdir()) for d in dirs)
