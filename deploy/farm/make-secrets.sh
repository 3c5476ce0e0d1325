#!/usr/bin/env bash
# Create the farm's secrets: a CA, the router's TLS certificate, a worker password, and filled-in
# copies of router-auth.json5 and worker-auth.json5 pointing at them.
#
#   deploy/farm/make-secrets.sh [OUT_DIR]        (default deploy/farm/secrets)
#   FARM_HOSTS="farm.lan,10.0.0.5" deploy/farm/make-secrets.sh   names the router certificate holds
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
out="${1:-$here/secrets}"
hosts="${FARM_HOSTS:-localhost,127.0.0.1}"
mkdir -p "$out"
out="$(cd "$out" && pwd)"
umask 077

san=""
IFS=',' read -ra names <<< "$hosts"
for name in "${names[@]}"; do
    if [[ "$name" =~ ^[0-9.]+$ || "$name" == *:* ]]; then san+="IP:$name,"; else san+="DNS:$name,"; fi
done
san="${san%,}"

openssl req -x509 -newkey rsa:2048 -nodes -days 825 -subj "/CN=navstack farm CA" \
    -keyout "$out/ca.key" -out "$out/ca.pem" 2>/dev/null
openssl req -newkey rsa:2048 -nodes -subj "/CN=${names[0]}" \
    -keyout "$out/router.key" -out "$out/router.csr" 2>/dev/null
printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n' \
    "$san" > "$out/router.ext"
openssl x509 -req -in "$out/router.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial \
    -days 825 -extfile "$out/router.ext" -out "$out/router.pem" 2>/dev/null
rm -f "$out/router.csr" "$out/router.ext" "$out/ca.srl"
printf "*\n" > "$out/.gitignore"  # secrets never enter the repository

password="$(openssl rand -hex 16)"
printf 'farm-worker:%s\n' "$password" > "$out/credentials.txt"
sed -e "s|deploy/farm/secrets|$out|g" "$here/router-auth.json5" > "$out/router-auth.json5"
sed -e "s|deploy/farm/secrets|$out|g" -e "s|CHANGE-ME|$password|" "$here/worker-auth.json5" > "$out/worker-auth.json5"
echo "make-secrets.sh: wrote CA, router certificate ($san), credentials and configs to $out"
