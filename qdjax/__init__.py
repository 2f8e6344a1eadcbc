"""qdjax: quality-diversity search for sparse rewards, in JAX (Novelty Search, TAXONS, SERENE, STAX)."""
from qdjax.algorithms import make, names

__version__ = "0.1.0"
__all__ = ["make", "names", "__version__"]
