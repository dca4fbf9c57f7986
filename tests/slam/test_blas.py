"""The filter's BLAS thread limit: one thread inside, the process's setting back outside."""

from __future__ import annotations

from threadpoolctl import threadpool_info, threadpool_limits

from gcs.slam.blas import single_threaded_blas


def _blas_threads() -> list[int]:
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]


def test_one_blas_thread_inside_and_the_setting_restored_outside():
    with threadpool_limits(limits=2, user_api="blas"):
        assert _blas_threads() and set(_blas_threads()) == {2}
        with single_threaded_blas():
            assert set(_blas_threads()) == {1}

        @single_threaded_blas()
        def inside() -> list[int]:
            return _blas_threads()

        assert set(inside()) == {1}
        assert set(_blas_threads()) == {2}
