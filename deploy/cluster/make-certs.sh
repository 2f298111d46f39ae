#!/bin/sh
# Makes a private CA and the certificates of a TLS cluster (zenoh/*-tls.json5, router-acl.json5):
#   router.pem   server certificate for the router's DNS name(s) or IP address(es)
#   learner.pem  client certificate, common name crowdnav-learner
#   actor.pem    client certificate, common name crowdnav-actor (shared by all actors)
# Usage: ./make-certs.sh OUT_DIR [ROUTER_NAME_OR_IP ...]   (default name: crowdnav-router)
# Copy OUT_DIR to /etc/crowdnav/tls on every machine; ca-key.pem stays with whoever signs.
set -eu
out=${1:?usage: make-certs.sh OUT_DIR [ROUTER_NAME_OR_IP ...]}
shift
[ $# -gt 0 ] || set -- crowdnav-router
mkdir -p "$out"
cd "$out"
days=825

openssl req -x509 -newkey rsa:3072 -nodes -keyout ca-key.pem -out ca.pem -days "$days" \
  -subj "/CN=crowdnav cluster CA" -addext "basicConstraints=critical,CA:TRUE" \
  -addext "keyUsage=critical,keyCertSign,cRLSign"

# sign NAME CN EXTENSIONS: NAME-key.pem (PKCS#8) and NAME.pem signed by the CA.
sign() {
  openssl req -newkey rsa:3072 -nodes -keyout "$1-key.pem" -out "$1.csr" -subj "/CN=$2"
  printf '%s\n' "$3" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -out "$1.pem" \
    -days "$days" -extfile "$1.ext"
  rm "$1.csr" "$1.ext"
}

# An address (digits and dots, or anything with a colon) is an IP SAN, the rest DNS names: the
# name a client dials in `tls/NAME:7447` must be one of them.
sans=
for n in "$@"; do
  case "$n" in
    *:*) sans="${sans}IP:$n," ;;
    *[!0-9.]*) sans="${sans}DNS:$n," ;;
    *) sans="${sans}IP:$n," ;;
  esac
done
sign router "$1" "subjectAltName=${sans%,}
extendedKeyUsage=serverAuth"
sign learner crowdnav-learner "extendedKeyUsage=clientAuth"
sign actor crowdnav-actor "extendedKeyUsage=clientAuth"
chmod 600 ./*-key.pem
echo "certificates in $out: ca.pem, router.pem, learner.pem, actor.pem (+ *-key.pem)"
