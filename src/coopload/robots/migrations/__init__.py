"""The robot registry's alembic migrations (env.py, versions/): run by coopload/robots/migrate.py."""
