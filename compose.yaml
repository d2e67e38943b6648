# Two handmodel replicas on one PostgreSQL (docs/postgres.md). An example, not a production
# setup: put a gRPC-aware load balancer in front of the replicas, keep the passwords in secrets,
# and back the database up with pg_dump.
#   docker compose up --build
#   grpcurl -plaintext localhost:50051 list        # replica a;  replica b on 50052
# The first clinic's API key is written by whichever replica starts first, into the shared
# `keys` volume (keys/first.key).
services:
  db:
    image: postgres:15-bookworm
    environment:
      POSTGRES_USER: postgres
      POSTGRES_PASSWORD: postgres-example-password
      POSTGRES_DB: handmodel
    volumes:
      - pgdata:/var/lib/postgresql/data
      - ./scripts/compose/init-roles.sql:/docker-entrypoint-initdb.d/10-roles.sql:ro
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "postgres", "-d", "handmodel"]
      interval: 5s
      timeout: 3s
      retries: 20

  a: &replica
    build: .
    depends_on:
      db:
        condition: service_healthy
    environment:
      HANDMODEL_DATABASE: postgres://handmodel_app:app-example-password@db/handmodel
      HANDMODEL_DATABASE_OWNER: postgres://handmodel_owner:owner-example-password@db/handmodel
      HANDMODEL_KEY_FILE: /keys/first.key
      HANDMODEL_LISTEN: 0.0.0.0:50051
    volumes:
      - keys:/keys
    ports:
      - "50051:50051"
    healthcheck:
      test: ["CMD", "handmodel", "health", "--timeout-s", "3"]
      interval: 10s
      timeout: 5s
      retries: 3

  b:
    <<: *replica
    ports:
      - "50052:50051"

volumes:
  pgdata:
  keys:
