#!/usr/bin/env bash
# Makes what a sweep needs on an untrusted network: a private CA, a certificate for the router
# host, one user/password per role on the bus, the router's access control (each role may
# send only on its own keys: `mcp bus-acl`), and the zenoh config files every node reads via
# MCP_ZENOH_CONFIG: router.json5 on the router host, client-<role>.json5 for the others.
#   deploy/make-tls.sh DIR ROUTER_HOST      (needs openssl and a built mcp: deploy/setup.sh)
# Then:  MCP_ZENOH_CONFIG=DIR/router.json5 mcp router --listen tls/0.0.0.0:7447
#        MCP_ZENOH_CONFIG=DIR/client-coordinator.json5 mcp sweep start … --router tls/ROUTER_HOST:7447
#        MCP_ZENOH_CONFIG=DIR/client-worker.json5 mcp worker --router tls/ROUTER_HOST:7447 …
#        MCP_ZENOH_CONFIG=DIR/client-evaluator.json5 mcp evaluator --router tls/ROUTER_HOST:7447
#        MCP_ZENOH_CONFIG=DIR/client-recorder.json5 mcp recorder --router tls/ROUTER_HOST:7447
#        MCP_ZENOH_CONFIG=DIR/client-watcher.json5 mcp watch --router tls/ROUTER_HOST:7447
#        (client-learner.json5: a stand-alone `mcp train --router`; a worker's learners use
#        the worker's file)
# Copy DIR/ca.pem and each host's client files (they hold passwords: keep them private).
set -euo pipefail
source "$(dirname "$0")/env.sh"
DIR=${1:?usage: deploy/make-tls.sh DIR ROUTER_HOST}
HOST=${2:?usage: deploy/make-tls.sh DIR ROUTER_HOST}
ROLES="learner evaluator worker coordinator recorder watcher"
command -v openssl >/dev/null || { echo "error: openssl is needed" >&2; exit 1; }
[ -x "$MCP_BIN" ] || { echo "error: $MCP_BIN is not built; run deploy/setup.sh first" >&2; exit 1; }
ACL=$("$MCP_BIN" bus-acl)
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
: > users.txt
chmod 600 ca.key router.key users.txt
for role in $ROLES; do
    pass=$(openssl rand -hex 16)
    echo "$role:$pass" >> users.txt
    cat > "client-$role.json5" <<JSON
{ transport: {
    link: { tls: { root_ca_certificate: "$DIR/ca.pem" } },
    auth: { usrpwd: { user: "$role", password: "$pass" } } } }
JSON
    chmod 600 "client-$role.json5"
done
ROUTER_PASS=$(openssl rand -hex 16)
cat > router.json5 <<JSON
{ transport: {
    link: { tls: { listen_private_key: "$DIR/router.key", listen_certificate: "$DIR/router.pem" } },
    auth: { usrpwd: { user: "router", password: "$ROUTER_PASS", dictionary_file: "$DIR/users.txt" } } },
  access_control: $ACL }
JSON
chmod 600 router.json5
echo "wrote $DIR: ca.pem, router.pem/.key, users.txt, router.json5, client-{${ROLES// /,}}.json5"
