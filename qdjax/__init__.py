"""qdjax: quality-diversity search for sparse rewards, in JAX (Novelty Search, TAXONS, SERENE, STAX)."""
from qdjax.algorithms import functions, make, names
from qdjax.search import Search, SearchConfig
from qdjax.task import Outcome

__version__ = "0.2.0"
__all__ = ["Outcome", "Search", "SearchConfig", "functions", "make", "names", "__version__"]
