#!/usr/bin/env bash
# Make a private CA and one server certificate for a ubrl cluster (openssl), plus a random bearer
# token, in DIR: ca.pem (give to clients: --tls-ca), server.pem and server.key (give to servers:
# --tls-cert, --tls-key), token (--token-file). The certificate names every host given (default:
# the service names of deploy/compose.yaml and deploy/k8s, and localhost), valid DAYS days.
#
#   deploy/tls/make-certs.sh DIR [HOST...]        (UBRL_CERT_DAYS, default 365)
#
# Keep ca.key out of the cluster (it signs new certificates); the rest is what the secrets hold.
set -euo pipefail
[[ $# -ge 1 ]] || { sed -n '2,9p' "$0"; exit 2; }
DIR=$1; shift
HOSTS=("$@")
[[ ${#HOSTS[@]} -gt 0 ]] || HOSTS=(replay learner ubrl-replay ubrl-learner ubrl-train localhost 127.0.0.1)
DAYS=${UBRL_CERT_DAYS:-365}
command -v openssl >/dev/null || { echo "make-certs.sh: openssl is required" >&2; exit 1; }
mkdir -p "$DIR"
umask 077
san=""
for h in "${HOSTS[@]}"; do
  if [[ $h =~ ^[0-9.]+$ || $h == *:* ]]; then san+="IP:$h,"; else san+="DNS:$h,"; fi
done
san=${san%,}
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days "$DAYS" \
  -subj "/CN=ubrl cluster CA" -keyout "$DIR/ca.key" -out "$DIR/ca.pem" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=ubrl" \
  -keyout "$DIR/server.key" -out "$DIR/server.csr" 2>/dev/null
printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=serverAuth\n' "$san" >"$DIR/server.ext"
openssl x509 -req -in "$DIR/server.csr" -CA "$DIR/ca.pem" -CAkey "$DIR/ca.key" -CAcreateserial \
  -days "$DAYS" -extfile "$DIR/server.ext" -out "$DIR/server.pem" 2>/dev/null
rm -f "$DIR/server.csr" "$DIR/server.ext" "$DIR/ca.srl"
[[ -s $DIR/token ]] || openssl rand -hex 32 >"$DIR/token"
# The services in the containers read these as root; the CA key stays private.
chmod 644 "$DIR/ca.pem" "$DIR/server.pem" "$DIR/server.key" "$DIR/token"
echo "wrote $DIR: ca.pem, server.pem + server.key (for ${HOSTS[*]}), token; ca.key (keep it out of the cluster)"
