# Two roimesh replicas sharing one PostgreSQL job store and one data volume
# (README: "Running several replicas"; docs/service.md has the details).
#   ROIMESH_TOKENS='s3cret-token:radiology' docker compose up --build
# Put the load balancer of your choice in front of 8081 and 8082: any
# replica answers for any job, event streams included.
services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: roimesh
      POSTGRES_PASSWORD: roimesh
      POSTGRES_DB: roimesh
    volumes:
      - roimesh-db:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "roimesh", "-d", "roimesh"]
      interval: 5s
      timeout: 3s
      retries: 10

  replica-a: &replica
    build: .
    image: roimesh
    depends_on:
      postgres:
        condition: service_healthy
    environment: &replica-env
      ROIMESH_DATABASE_URL: postgres://roimesh:roimesh@postgres:5432/roimesh
      ROIMESH_REPLICA_ID: replica-a
      ROIMESH_TOKENS: ${ROIMESH_TOKENS:?set ROIMESH_TOKENS to token:tenant pairs}
    # The image's /data (ROIMESH_DATA_DIR): one volume, mounted by every replica.
    volumes:
      - roimesh-data:/data
    ports:
      - "8081:8080"
    stop_grace_period: 30s

  replica-b:
    <<: *replica
    environment:
      <<: *replica-env
      ROIMESH_REPLICA_ID: replica-b
    ports:
      - "8082:8080"

volumes:
  roimesh-db:
  roimesh-data:
