#!/usr/bin/env bash
# Makes a certificate authority and one certificate per process identity for the
# mutually authenticated TLS links of config/security/*.json5 (docs/security.md).
#
#   config/security/gen-certs.sh OUT_DIR [SAN ...]
#
# OUT_DIR gets ca.pem (the CA certificate every process trusts), ca.key (the CA's key:
# keep it off the control computers), and <name>.pem / <name>.key for each name below.
# The certificate's subject CN is the name, which is what the access control matches.
# SAN entries (default: IP:127.0.0.1 DNS:localhost) are put into every certificate; a
# process that connects checks the other end's certificate against the address it
# connects to, so list every address or host name the processes listen on, e.g.
#   gen-certs.sh /etc/rehabexos/certs IP:10.0.0.11 IP:10.0.0.12 DNS:plant.local
# NAMES (environment) overrides the names; CA_CN the CA's name; DAYS the validity.
#
# Keys are ECDSA P-256 in PKCS#8 (what zenoh's rustls reads), written with mode 600.
# Nothing here is secret until it has run: no key is ever committed to the repository.
set -euo pipefail

if [[ $# -lt 1 || "$1" == -h || "$1" == --help ]]; then
    sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'
    exit 2
fi
command -v openssl >/dev/null || { echo "gen-certs.sh: openssl is not installed" >&2; exit 1; }

out="$1"
shift
sans=("$@")
[[ ${#sans[@]} -gt 0 ]] || sans=(IP:127.0.0.1 DNS:localhost)
san_list=$(IFS=,; echo "${sans[*]}")
names=${NAMES:-"supervisor agent-J1 agent-J2 agent-J3 agent-J4 plant monitor"}
ca_cn=${CA_CN:-"rehabexos-ca"}
days=${DAYS:-825}

mkdir -p "$out"
umask 077
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

if [[ ! -s "$out/ca.pem" || ! -s "$out/ca.key" ]]; then
    key "$out/ca.key"
    openssl req -x509 -new -key "$out/ca.key" -sha256 -days "$days" -subj "/CN=$ca_cn" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -out "$out/ca.pem"
fi

cat > "$work/ext.cnf" <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san_list
EXT

for name in $names; do
    key "$out/$name.key"
    openssl req -new -key "$out/$name.key" -subj "/CN=$name" -out "$work/$name.csr"
    openssl x509 -req -in "$work/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
        -CAcreateserial -CAserial "$work/ca.srl" -sha256 -days "$days" \
        -extfile "$work/ext.cnf" -out "$out/$name.pem" 2>/dev/null
done
chmod 644 "$out"/*.pem
echo "gen-certs.sh: CA $out/ca.pem, certificates for: $names (SAN $san_list)"
