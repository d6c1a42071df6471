-- The Prefect server's own database beside the registry's (POSTGRES_DB creates `humanego`).
CREATE DATABASE prefect OWNER humanego;
