#!/usr/bin/env bash
# Make sure PostgreSQL and Redis answer for the tests; start them if installed but stopped.
# Fails loudly: the PostgreSQL and Redis tests are never skipped silently.
set -uo pipefail
pg_ok() { pg_isready -h 127.0.0.1 -p 5432 -q 2>/dev/null || psql -h 127.0.0.1 -U postgres -c 'select 1' >/dev/null 2>&1; }
redis_ok() { (exec 3<>/dev/tcp/127.0.0.1/6379 && printf 'PING\r\n' >&3 && head -c 5 <&3 | grep -q PONG) 2>/dev/null; }
if ! pg_ok; then
  if [ -d /etc/postgresql ]; then
    echo "services: starting PostgreSQL"
    pg_ctlcluster --skip-systemctl-redirect "$(ls /etc/postgresql | head -1)" main start || true
    for _ in $(seq 1 30); do pg_ok && break; sleep 1; done
  fi
  pg_ok || { echo "services: PostgreSQL is not reachable on 127.0.0.1:5432 and could not be started" >&2; exit 1; }
fi
if ! redis_ok; then
  if command -v redis-server >/dev/null; then
    echo "services: starting Redis"
    redis-server --daemonize yes --bind 127.0.0.1 --port 6379 --save "" --appendonly no || true
    for _ in $(seq 1 30); do redis_ok && break; sleep 0.5; done
  fi
  redis_ok || { echo "services: Redis is not reachable on 127.0.0.1:6379 and could not be started" >&2; exit 1; }
fi
# Browser tests drive the system Chromium with Playwright.
if [ ! -x /usr/bin/chromium ]; then
  echo "services: installing chromium (apt-get)"
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
    || { echo "services: could not install chromium" >&2; exit 1; }
fi
echo "services: PostgreSQL, Redis and Chromium ready"
