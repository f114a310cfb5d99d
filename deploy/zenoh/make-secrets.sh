#!/bin/sh
# Make the secrets of a secured Zenoh router for MBOA (see README.md in this directory):
#
#   deploy/zenoh/make-secrets.sh DIR HOST [HOST...]
#
# writes into DIR (created, mode 0700; every file 0600 but the certificates):
#   ca.pem, ca-key.pem        a certificate authority of its own (keep ca-key.pem offline: it signs routers)
#   router.pem, router-key.pem  the router's TLS certificate for HOST... (DNS names or IP addresses), 825 days
#   credentials.txt           the router's user/password dictionary: mboa-server and mboa-worker, random
#   server.json5              the Zenoh configuration of `mboa serve --zenoh-config`: user mboa-server
#   worker.json5              the Zenoh configuration of `mboa worker --zenoh-config`: user mboa-worker
# The client configurations name the CA as DIR/ca.pem; edit that path where DIR is mounted elsewhere.
# Nothing here is committed: tests/test_zenoh_security.py runs this script into a temporary directory.
set -eu

if [ "$#" -lt 2 ]; then
    echo "usage: $0 DIR HOST [HOST...]   (HOST: the router's DNS names or IP addresses)" >&2
    exit 2
fi
dir=$1
shift
umask 077
mkdir -p "$dir"
dir=$(cd "$dir" && pwd)
for name in ca.pem ca-key.pem router.pem router-key.pem credentials.txt server.json5 worker.json5; do
    if [ -e "$dir/$name" ]; then
        echo "$0: $dir/$name exists; not overwriting any secret" >&2
        exit 1
    fi
done

san=""
for host in "$@"; do
    case $host in
        *[!0-9.]* | "") case $host in *:*) kind=IP ;; *) kind=DNS ;; esac ;;
        *) kind=IP ;;
    esac
    san="${san:+$san,}$kind:$host"
done

openssl req -x509 -newkey rsa:3072 -nodes -sha256 -days 3650 -subj "/CN=MBOA Zenoh CA" \
    -keyout "$dir/ca-key.pem" -out "$dir/ca.pem" 2>/dev/null
openssl req -newkey rsa:3072 -nodes -sha256 -subj "/CN=$1" \
    -keyout "$dir/router-key.pem" -out "$dir/router.csr" 2>/dev/null
cat > "$dir/router.ext" <<EOF
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature, keyEncipherment
extendedKeyUsage = serverAuth
subjectAltName = $san
EOF
openssl x509 -req -sha256 -days 825 -in "$dir/router.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca-key.pem" \
    -CAcreateserial -extfile "$dir/router.ext" -out "$dir/router.pem" 2>/dev/null
rm -f "$dir/router.csr" "$dir/router.ext" "$dir/ca.srl"
chmod 644 "$dir/ca.pem" "$dir/router.pem"

# 24 random bytes in base64: no ':' (the dictionary's separator), no quote (the JSON5 strings').
server_password=$(openssl rand -base64 24)
worker_password=$(openssl rand -base64 24)
printf 'mboa-server:%s\nmboa-worker:%s\n' "$server_password" "$worker_password" > "$dir/credentials.txt"

for who in server worker; do
    if [ "$who" = server ]; then
        password=$server_password command=serve
    else
        password=$worker_password command=worker
    fi
    cat > "$dir/$who.json5" <<EOF
// The Zenoh configuration of an MBOA $who joining the secured router (mboa $command --zenoh-config).
// MBOA lays its own mode, endpoints, scouting and lease over this. Secret: mode 0600.
{
  transport: {
    auth: {
      usrpwd: { user: "mboa-$who", password: "$password" },
    },
    link: {
      tls: {
        // The CA that signed the router's certificate: a tls/ endpoint is trusted through it only.
        root_ca_certificate: "$dir/ca.pem",
      },
    },
  },
}
EOF
done
echo "$0: wrote the CA, the router's certificate for $*, credentials.txt, server.json5 and" \
    "worker.json5 in $dir" >&2
