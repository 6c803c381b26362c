#!/usr/bin/env bash
# Make sure a Redis answers on $REDIS_HOST:$REDIS_PORT (default 127.0.0.1:6379).
# Starts a throw-away redis-server (no persistence) when none answers.
set -euo pipefail
host=${REDIS_HOST:-127.0.0.1}
port=${REDIS_PORT:-6379}

ping() {
  if command -v redis-cli >/dev/null 2>&1; then
    redis-cli -h "$host" -p "$port" ping 2>/dev/null | grep -q PONG
  else
    # bash's /dev/tcp: send PING, expect +PONG.
    exec 3<>"/dev/tcp/$host/$port" 2>/dev/null || return 1
    printf 'PING\r\n' >&3
    read -r -t 2 reply <&3 || true
    exec 3>&-
    [[ "${reply:-}" == +PONG* ]]
  fi
}

if ping; then
  exit 0
fi
if ! command -v redis-server >/dev/null 2>&1; then
  cat >&2 <<MSG
No Redis answers on $host:$port and redis-server is not installed.
Install and start one, then run this again:
  Debian/Ubuntu:  sudo apt-get install -y redis-server
  macOS:          brew install redis
  Docker:         docker run -d -p 6379:6379 redis:7
MSG
  exit 1
fi
mkdir -p var
redis-server --daemonize yes --bind "$host" --port "$port" --save "" --appendonly no \
  --dir "$PWD/var" --logfile "$PWD/var/redis.log"
for _ in $(seq 50); do
  ping && { echo "started redis-server on $host:$port"; exit 0; }
  sleep 0.1
done
echo "redis-server did not answer on $host:$port; see var/redis.log" >&2
exit 1
