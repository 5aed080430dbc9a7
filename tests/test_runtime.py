"""limit_threads caps torch and the OpenMP runtime FAISS shares with it."""

import faiss
import torch

from findernet.runtime import limit_threads


def test_thread_cap_holds_for_torch_and_faiss():
    try:
        assert limit_threads(2) == 2
        assert torch.get_num_threads() == 2 and faiss.omp_get_max_threads() == 2
    finally:
        limit_threads(1)
    assert torch.get_num_threads() == 1 and faiss.omp_get_max_threads() == 1
