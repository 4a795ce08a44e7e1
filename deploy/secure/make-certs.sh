#!/bin/sh
# Make a CA and a TLS certificate for the secure profile's router (docs/security.md).
#
#   deploy/secure/make-certs.sh DIR NAME [NAME ...]
#
# DIR   output folder (made, mode 0700): ca.pem, ca.key, router.pem, router.key
# NAME  the router's DNS names or IP addresses, as the clients write them in
#       connect/endpoints (tls/NAME:7447); the first is also the certificate's CN
#
# ca.pem goes to every client host (root_ca_certificate); ca.key signs certificates and
# stays offline; router.key stays on the router's host. DAYS (default 365) sets the validity.
set -eu
if [ $# -lt 2 ]; then
    echo "usage: $0 DIR NAME [NAME ...]" >&2
    exit 2
fi
dir=$1
shift
days=${DAYS:-365}
san=""
for name in "$@"; do
    case $name in
        *:*) kind=IP ;;  # IPv6
        *[!0-9.]*) kind=DNS ;;
        *) kind=IP ;;
    esac
    san="${san:+$san,}$kind:$name"
done
umask 077
mkdir -p "$dir"
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days "$days" \
    -subj "/CN=rd2oc swarm CA" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -keyout "$dir/ca.key" -out "$dir/ca.pem"
openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj "/CN=$1" \
    -keyout "$dir/router.key" -out "$dir/router.csr"
printf 'subjectAltName=%s\nbasicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth\n' \
    "$san" >"$dir/router.ext"
openssl x509 -req -in "$dir/router.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" -CAcreateserial \
    -days "$days" -extfile "$dir/router.ext" -out "$dir/router.pem"
rm -f "$dir/router.csr" "$dir/router.ext" "$dir/ca.srl"
chmod 644 "$dir/ca.pem" "$dir/router.pem"
echo "written to $dir: ca.pem (for the clients), router.pem and router.key (the router), ca.key (keep offline); names: $san"
