#!/usr/bin/env bash
# Certificates for the compose deployment's Zenoh TLS (mutual): one CA, the router's
# certificate (name "zenoh", as services reach it), and one client certificate per
# subject of the router's access control (docker/zenoh-router.json5): each vehicle id
# (dfav1 ...), the learner of each vehicle (dfav1-learner ...) and the ground ("gcs",
# used by the viewer). The common name is what the router's policies match.
#
#   docker/make-certs.sh [OUT_DIR] [VEHICLE_ID ...]     (default: docker/certs dfav1)
#
# Keys are written with mode 0600; keep OUT_DIR out of version control.
set -euo pipefail
out="${1:-$(dirname "$0")/certs}"
shift || true
vehicles=("$@")
[ ${#vehicles[@]} -gt 0 ] || vehicles=(dfav1)
days=825
mkdir -p "$out"
umask 077

if [ ! -f "$out/ca.key" ]; then
  openssl req -x509 -newkey rsa:3072 -nodes -days "$days" -subj "/CN=dfav-ca" \
    -keyout "$out/ca.key" -out "$out/ca.pem" 2>/dev/null
fi

issue() {   # name, subjectAltName
  local name="$1" san="$2"
  openssl req -newkey rsa:3072 -nodes -subj "/CN=$name" \
    -keyout "$out/$name.key" -out "$out/$name.csr" 2>/dev/null
  printf 'subjectAltName=%s\nextendedKeyUsage=serverAuth,clientAuth\n' "$san" > "$out/$name.ext"
  openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
    -CAcreateserial -days "$days" -extfile "$out/$name.ext" -out "$out/$name.pem" 2>/dev/null
  rm -f "$out/$name.csr" "$out/$name.ext"
}

issue zenoh "DNS:zenoh,DNS:localhost,IP:127.0.0.1"
issue gcs "DNS:gcs"
for v in "${vehicles[@]}"; do
  issue "$v" "DNS:$v"
  issue "$v-learner" "DNS:$v-learner"
done
chmod 0644 "$out"/*.pem
echo "certificates in $out: ca.pem, zenoh, gcs, ${vehicles[*]} (+ -learner)"
