-- The two roles of docs/postgres.md, created once when the compose database is initialised.
CREATE ROLE handmodel_owner LOGIN PASSWORD 'owner-example-password' NOSUPERUSER BYPASSRLS;
CREATE ROLE handmodel_app LOGIN PASSWORD 'app-example-password' NOSUPERUSER NOBYPASSRLS;
ALTER DATABASE handmodel OWNER TO handmodel_owner;
ALTER SCHEMA public OWNER TO handmodel_owner;
