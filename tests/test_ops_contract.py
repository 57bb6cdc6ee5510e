"""The op contract (``ops_contract.OpContract``) on the CPU backends: C++ and the reference.

The Triton backend runs the same contract in ``test_triton.py``.
"""

from __future__ import annotations

import pytest
from ops_contract import OpContract
from ops_samples import require_cpp


class TestCppBackend(OpContract):
    backend_name = "cpp"

    @pytest.fixture(autouse=True)
    def _built(self):
        require_cpp()


class TestReferenceBackend(OpContract):
    backend_name = "reference"
