#!/usr/bin/env bash
# Throwaway TLS certificates for a test or a trial run: a CA and a server certificate for
# localhost / 127.0.0.1 (plus any extra subjectAltName entries given), valid for 2 days.
# Usage: deploy/make_certs.sh DIR [SAN ...]   e.g. deploy/make_certs.sh /tmp/certs IP:10.0.0.1
# Writes DIR/ca.pem, DIR/ca.key, DIR/server.pem, DIR/server.key (keys 0600). Never commit them.
set -euo pipefail
dir=${1:?usage: make_certs.sh DIR [SAN ...]}
shift
san="DNS:localhost,IP:127.0.0.1"
for extra in "$@"; do san="$san,$extra"; done
mkdir -p "$dir"
umask 077
openssl req -x509 -newkey rsa:2048 -nodes -days 2 -subj "/CN=eciton-test-ca" \
  -keyout "$dir/ca.key" -out "$dir/ca.pem" 2>/dev/null
openssl req -newkey rsa:2048 -nodes -subj "/CN=localhost" \
  -keyout "$dir/server.key" -out "$dir/server.csr" 2>/dev/null
openssl x509 -req -in "$dir/server.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" \
  -CAcreateserial -days 2 -out "$dir/server.pem" \
  -extfile <(printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\n' "$san") 2>/dev/null
rm -f "$dir/server.csr" "$dir/ca.srl"
chmod 644 "$dir/ca.pem" "$dir/server.pem"
