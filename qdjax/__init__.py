"""qdjax: quality-diversity search for sparse rewards, in JAX (Novelty Search, TAXONS, SERENE, STAX)."""
from qdjax.algorithms import functions, make, names

__version__ = "0.1.0"
__all__ = ["functions", "make", "names", "__version__"]
