#!/usr/bin/env bash
# Makes what a sweep needs on an untrusted network: a private CA, a certificate for the router
# host, a user/password, and the two zenoh config files every node reads via
# MCP_ZENOH_CONFIG (router.json5 on the router host, client.json5 everywhere else).
#   deploy/make-tls.sh DIR ROUTER_HOST [USER]      (needs openssl)
# Then:  MCP_ZENOH_CONFIG=DIR/router.json5 mcp router --listen tls/0.0.0.0:7447
#        MCP_ZENOH_CONFIG=DIR/client.json5 mcp worker --router tls/ROUTER_HOST:7447 …
# Copy DIR/ca.pem and DIR/client.json5 (it holds the password: keep it private) to the others.
set -euo pipefail
DIR=${1:?usage: deploy/make-tls.sh DIR ROUTER_HOST [USER]}
HOST=${2:?usage: deploy/make-tls.sh DIR ROUTER_HOST [USER]}
USER_NAME=${3:-mcp}
command -v openssl >/dev/null || { echo "error: openssl is needed" >&2; exit 1; }
mkdir -p "$DIR"; cd "$DIR"; DIR=$(pwd)
if [ -e ca.pem ]; then echo "error: $DIR already holds a CA; use another directory" >&2; exit 1; fi
openssl req -x509 -newkey rsa:3072 -nodes -keyout ca.key -out ca.pem -days 365 -subj "/CN=mcp-sweep-ca" 2>/dev/null
openssl req -newkey rsa:3072 -nodes -keyout router.key -out router.csr -subj "/CN=$HOST" 2>/dev/null
case $HOST in
    *[!0-9.]*) SAN="DNS:$HOST" ;;
    *) SAN="IP:$HOST" ;;
esac
printf "subjectAltName=%s\n" "$SAN" > san.cnf
openssl x509 -req -in router.csr -CA ca.pem -CAkey ca.key -CAcreateserial -out router.pem -days 365 -extfile san.cnf 2>/dev/null
rm -f router.csr san.cnf
PASS=$(openssl rand -hex 16)
echo "$USER_NAME:$PASS" > users.txt
chmod 600 ca.key router.key users.txt
cat > router.json5 <<JSON
{ transport: {
    link: { tls: { listen_private_key: "$DIR/router.key", listen_certificate: "$DIR/router.pem" } },
    auth: { usrpwd: { user: "$USER_NAME", password: "$PASS", dictionary_file: "$DIR/users.txt" } } } }
JSON
cat > client.json5 <<JSON
{ transport: {
    link: { tls: { root_ca_certificate: "$DIR/ca.pem" } },
    auth: { usrpwd: { user: "$USER_NAME", password: "$PASS" } } } }
JSON
chmod 600 router.json5 client.json5
echo "wrote $DIR: ca.pem, router.pem/.key, users.txt, router.json5, client.json5 (user $USER_NAME)"
