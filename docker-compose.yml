# The console and its PostgreSQL. `POSTGRES_PASSWORD=... docker compose up`; the API is then on
# http://127.0.0.1:8000 and the first start writes one token per role to the recordings volume
# (/var/lib/ultradp/tokens.txt). The 3D view is served through the API's proxy only: no Viser port.
name: ultradp
services:
  console:
    build: .
    image: ultradp-console:0.1.0
    environment:
      DATABASE_URL: postgresql+psycopg://ultradp:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@db:5432/ultradp
      ULTRADP_DATA: /var/lib/ultradp
    volumes:
      - recordings:/var/lib/ultradp
    ports:
      - "127.0.0.1:8000:8000"
    depends_on:
      db:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 30s
    stop_signal: SIGTERM
    stop_grace_period: 30s  # a running scan retracts and ends `shutdown`
    restart: unless-stopped
  db:
    image: postgres:15
    environment:
      POSTGRES_USER: ultradp
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
      POSTGRES_DB: ultradp
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U ultradp -d ultradp"]
      interval: 5s
      timeout: 5s
      retries: 10
    restart: unless-stopped
volumes:
  recordings:
  pgdata:
