"""ggsd.nn.cpu_threads: task lists on PyTorch's OpenMP threads."""

import threading

import pytest
import torch

from ggsd.nn import cpu_threads


@pytest.fixture
def two_threads():
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(threads)


needs_openmp = pytest.mark.skipif(
    cpu_threads._openmp() is None, reason="PyTorch without an OpenMP runtime"
)


@needs_openmp
def test_parts_run_side_by_side_on_the_openmp_threads(two_threads):
    seen = []

    def part(i, items):
        seen.append((i, threading.get_native_id()))
        return i, list(items), torch.is_grad_enabled(), cpu_threads.parallel_parts(5)

    results = cpu_threads.run_parts(part, list(range(7)))
    # items[i::n], in part order; gradients off; no nested split inside a part.
    assert results == [(0, [0, 2, 4, 6], False, 1), (1, [1, 3, 5], False, 1)]
    assert len({tid for _, tid in seen}) == 2  # two threads
    assert (0, threading.get_native_id()) in seen  # part 0 on the calling thread
    assert torch.get_num_threads() == 2 and torch.is_grad_enabled()


@needs_openmp
def test_parts_compute_what_one_thread_does(two_threads):
    torch.manual_seed(0)
    a, b = torch.randn(64, 300, 48), torch.randn(48, 32)
    out = torch.empty(64, 300, 32)

    def part(_, rows):
        for r in rows:
            torch.mm(a[r], b, out=out[r])

    cpu_threads.run_parts(part, range(64))
    torch.testing.assert_close(out, a @ b)


@needs_openmp
def test_parts_run_mkl_single_threaded_and_restore_its_setting(two_threads):
    setter = cpu_threads._mkl_local_threads()
    if setter is None:
        pytest.skip("PyTorch without MKL")
    # Inside a part this thread's MKL setting is 1 (setting it again returns the previous 1);
    # afterwards the caller's own setting is what it was (torch.set_num_threads sets it).
    before = setter(3)
    setter(before)
    assert cpu_threads.run_parts(lambda i, _: setter(1), [0, 1]) == [1, 1]
    assert setter(before) == before
    # Restored after a failing part too.
    with pytest.raises(ValueError):
        cpu_threads.run_parts(lambda i, _: (_ for _ in ()).throw(ValueError("no")), [0, 1])
    assert setter(before) == before


@needs_openmp
def test_a_product_in_a_part_is_the_single_threaded_one(two_threads):
    # After torch.set_num_threads (the fixture's), MKL's dynamic adjustment is off: without
    # the part's own MKL setting a product there would run MKL's nested threaded kernels,
    # rounded differently from one thread's (and slower).
    if cpu_threads._mkl_local_threads() is None:
        pytest.skip("PyTorch without MKL")
    generator = torch.Generator().manual_seed(0)
    a, b = torch.randn(303, 864, generator=generator), torch.randn(864, 96, generator=generator)
    torch.set_num_threads(1)
    one = torch.mm(a, b)
    torch.set_num_threads(2)
    products = cpu_threads.run_parts(lambda i, _: torch.mm(a, b), [0, 1])
    assert len(products) == 2 and all(torch.equal(p, one) for p in products)


@needs_openmp
def test_a_failing_part_raises_after_every_part_finished(two_threads):
    done = []

    def part(i, items):
        if i == 0:
            raise ValueError("part 0 fails")
        done.append(i)

    with pytest.raises(ValueError, match="part 0 fails"):
        cpu_threads.run_parts(part, [1, 2, 3])
    assert done == [1]
    assert cpu_threads.run_parts(lambda i, items: sum(items), [1, 2, 3]) == [4, 2]  # still works


def test_one_part_at_one_thread_or_one_item(monkeypatch):
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert cpu_threads.parallel_parts(10) == 1
        with torch.enable_grad():
            # One part runs on the caller's thread, with the caller's gradient mode.
            assert cpu_threads.run_parts(
                lambda i, it: (i, list(it), torch.is_grad_enabled()), [3, 4]
            ) == [(0, [3, 4], True)]
        torch.set_num_threads(2)
        assert cpu_threads.parallel_parts(1) == 1
        monkeypatch.setattr(cpu_threads, "_openmp", lambda: None)  # another parallel backend
        assert cpu_threads.parallel_parts(10) == 1
        assert cpu_threads.run_parts(lambda i, it: len(it), [1, 2, 3]) == [3]
    finally:
        torch.set_num_threads(threads)


@needs_openmp
def test_a_runtime_giving_fewer_threads_still_runs_every_part(two_threads, monkeypatch):
    openmp = cpu_threads._openmp()

    class OneThread:
        in_parallel = openmp.in_parallel
        thread_num = openmp.thread_num

        @staticmethod
        def parallel(callback, data, n, flags):
            callback(None)  # as a runtime under OMP_THREAD_LIMIT=1: the caller alone

    monkeypatch.setattr(cpu_threads, "_openmp", lambda: OneThread)
    assert cpu_threads.run_parts(lambda i, it: (i, list(it)), [5, 6, 7]) == [(0, [5, 7]), (1, [6])]
