"""Researcher accounts: login and sessions (auth, routes), accounts and the export log
(accounts), the login limit, password hashing."""
