"""Plain service functions: the web routes stay thin over these."""
