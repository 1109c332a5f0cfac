"""Shared test set-up: the repository root on sys.path, and one torch thread per test.

The tests' tensors are small, so a second thread only adds synchronisation; on a machine whose
cores are shared with other jobs, OpenMP's spin-waiting can then make an op wait for a
descheduled thread (seconds instead of milliseconds). One thread keeps the suite fast and steady.
"""
import os
import sys

import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
