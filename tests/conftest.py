"""Suite-wide settings."""

import importlib

import pytest
from threadpoolctl import threadpool_limits


@pytest.fixture(scope="session", autouse=True)
def one_blas_thread():
    """One BLAS thread in the test process, as in every process the suite starts (hil.experiments.
    SINGLE_THREAD_BLAS). On the 2-core machine beside one busy core, slycot's hinfsyn (the LTI vertex
    bounds) took 8-10 s with OpenBLAS's own threads and 3-3.4 s with one (17-19 s against 4-5 s under
    the suite's load), measured; the results are the same computation's. slycot brings its own
    OpenBLAS, so it is loaded first (threadpoolctl limits the libraries loaded at the time)."""
    importlib.import_module("slycot")
    with threadpool_limits(limits=1, user_api="blas"):
        yield
