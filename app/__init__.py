"""Web app: serves clips to participants and stores their labels."""
