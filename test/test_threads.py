"""CPU thread budget: torch's pool and every loaded OpenBLAS, read back from the libraries."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from fmap_vpr.threads import available_cores, thread_budget


def test_thread_budget_is_the_request_or_all_cores():
    assert thread_budget(3) == 3
    assert thread_budget(1) == 1
    assert thread_budget(0) == available_cores() == len(os.sched_getaffinity(0))


def run_isolated(code: str) -> str:
    """Run ``code`` in a fresh interpreter (thread pools are process-wide); return stdout."""
    done = subprocess.run([sys.executable, '-c', textwrap.dedent(code)], capture_output=True,
                          text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    return done.stdout


@pytest.mark.slow
def test_limit_threads_sets_torch_and_every_loaded_openblas():
    # What the libraries themselves report (their own getters), not what we stored.
    out = json.loads(run_isolated("""
        import json, cv2, numpy, torch
        from fmap_vpr.threads import blas_threads, limit_threads
        names = sorted(blas_threads())
        assert limit_threads(3) == 3
        first = [torch.get_num_threads(), blas_threads()]
        limit_threads(2, blas=2)
        print(json.dumps([names, first, [torch.get_num_threads(), blas_threads()]]))
    """))
    names, first, second = out
    assert any('scipy_openblas' in name for name in names), out  # numpy's own OpenBLAS
    assert first == [3, dict.fromkeys(names, 1)]
    assert second == [2, dict.fromkeys(names, 2)]


def test_limit_threads_refuses_zero():
    from fmap_vpr.threads import limit_threads
    with pytest.raises(ValueError, match='>= 1'):
        limit_threads(0)
