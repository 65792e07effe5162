"""The service's database: SQLAlchemy 2.0 tables, engine and sessions, migrations, query functions."""
