"""A basis that counts how often it is traced, for the tests that nothing recompiles."""

import fatjax


class CountingBasis(fatjax.AbstractBasis):
    """Wraps a basis and counts its traces: Python code runs only while tracing, and the
    basis is evaluated only inside compiled solves."""

    inner: fatjax.AbstractBasis
    traces = [0]

    @property
    def size(self):
        return self.inner.size

    def __call__(self, t, x):
        CountingBasis.traces[0] += 1
        return self.inner(t, x)
