"""The ncpdoom processes: thin shells around ``common`` that talk over Zenoh."""

import common  # noqa: F401  (first: caps BLAS/OpenMP threads before numpy and torch load)
