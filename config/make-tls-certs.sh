#!/bin/sh
# ppor: throwaway or lab certificates and a password file for zenoh-tls-router.json5 and
# zenoh-tls-client.json5 (TLS with client certificates, plus user/password).
#
#   sh config/make-tls-certs.sh DIR [HUB_ADDRESS ...]
#   sh config/make-tls-certs.sh /etc/ppor/zenoh 192.168.1.10
#
# Writes into DIR (created, mode 700):
#   ca.pem, ca-key.pem        the certificate authority (keep ca-key.pem off the hosts)
#   hub.pem, hub-key.pem      the router's certificate, valid for 127.0.0.1, localhost and
#                             every HUB_ADDRESS (an IP or a DNS name clients dial)
#   client.pem, client-key.pem  a client certificate (copy to every host that runs a client)
#   users.txt                 the router's user:password dictionary, user "ppor" with a
#                             random password, which it prints for the client file
# Everything is EC P-256, valid for DAYS days (default 825). Needs the openssl CLI.
set -eu

[ $# -ge 1 ] || { echo "usage: sh $0 DIR [HUB_ADDRESS ...]" >&2; exit 2; }
dir=$1
shift
days=${DAYS:-825}
umask 077
mkdir -p "$dir"
cd "$dir"

san="IP:127.0.0.1,DNS:localhost"
for addr in "$@"; do
  case $addr in
    *[!0-9.]*) case $addr in *:*) san="$san,IP:$addr" ;; *) san="$san,DNS:$addr" ;; esac ;;
    *) san="$san,IP:$addr" ;;
  esac
done

newkey() {  # $1: name; a P-256 key and a certificate request for CN=$2
  openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
    -subj "/CN=$2" -keyout "$1-key.pem" -out "$1.csr" 2>/dev/null
}

sign() {  # $1: name; $2: extensions; signs $1.csr with the CA
  printf '%s\n' "$2" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial \
    -days "$days" -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}

openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
  -subj "/CN=ppor zenoh CA" -days "$days" -keyout ca-key.pem -out ca.pem \
  -addext "basicConstraints=critical,CA:TRUE" \
  -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null

newkey hub "ppor hub"
sign hub "subjectAltName=$san
basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth"

newkey client "ppor client"
sign client "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth"

password=$(openssl rand -hex 16)
printf 'ppor:%s\n' "$password" > users.txt
rm -f ca.srl
echo "wrote $(pwd): ca.pem ca-key.pem hub.pem hub-key.pem client.pem client-key.pem users.txt"
echo "hub certificate valid for: $san"
echo "password of user ppor (put it in zenoh-tls-client.json5): $password"
