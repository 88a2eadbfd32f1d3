"""Analysis of estimates: error and consistency metrics, observability."""
