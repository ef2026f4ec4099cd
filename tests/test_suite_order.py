"""The suite's file order (conftest.FILE_SECONDS): every listed file exists, so a renamed or
removed file cannot leave a stale entry while its successor silently runs last."""

from pathlib import Path

from conftest import FILE_SECONDS


def test_every_timed_test_file_exists():
    here = Path(__file__).resolve().parent
    missing = sorted(name for name in FILE_SECONDS if not (here / name).is_file())
    assert not missing, f"conftest.FILE_SECONDS lists files that do not exist: {missing}"
