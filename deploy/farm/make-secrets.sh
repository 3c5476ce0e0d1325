#!/usr/bin/env bash
# Create the farm's secrets: a CA, the router's TLS certificate, one login per worker and one for
# the tuner, and filled-in copies of the configs here pointing at them:
#   router-auth.json5       the farm router's (the tuner's) config, with one ACL rule per worker
#   worker-<id>.json5       worker <id>'s link (login worker-<id>), one file per worker
#   tuner-auth.json5        a tuner's or evaluator's link when it joins a separate router
# and the stack's log-ins, for `navstack up/run --secrets OUT_DIR` (the same CA and router certificate):
#   stack/credentials.txt   the stack router's log-ins, one identity per process (shared/runtime/access.py)
#   stack/<identity>.json5  one identity's link (login <identity>)
#
#   deploy/farm/make-secrets.sh [OUT_DIR]          (default deploy/farm/secrets)
#   FARM_WORKERS="a,b,c"  worker ids (default w1,w2,w3); letters, digits, '_' and '-'
#   FARM_HOSTS="farm.lan,10.0.0.5"  names the router certificate holds (default localhost,127.0.0.1;
#                                   HOSTS is read too, for a stack host)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
out="${1:-$here/secrets}"
hosts="${HOSTS:-${FARM_HOSTS:-localhost,127.0.0.1}}"
identities="$(cd "$here/../.." && python3 -m shared.runtime.access)"
IFS=',' read -ra workers <<< "${FARM_WORKERS:-w1,w2,w3}"
for id in "${workers[@]}"; do
    [[ "$id" =~ ^[A-Za-z0-9_-]+$ ]] || { echo "make-secrets.sh: bad worker id '$id'" >&2; exit 2; }
done
mkdir -p "$out/stack"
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

# credentials and the tuner's link
paths=(-e "s|deploy/farm/secrets|$out|g")
password="$(openssl rand -hex 16)"
printf 'tuner:%s\n' "$password" > "$out/credentials.txt"
sed "${paths[@]}" -e "s|worker-CHANGE-ID|tuner|" -e "s|CHANGE-ME|$password|" \
    -e "s|^//.*|// the tuner's (or navstack eval's) link to a separate farm router: login tuner|" \
    "$here/worker-auth.json5" | awk '!(/^\/\// && seen++)' > "$out/tuner-auth.json5"

# one login per worker; the router's ACL lets worker-<id> declare only its own keys
rules="" subjects="" policies=""
for id in "${workers[@]}"; do
    password="$(openssl rand -hex 16)"
    printf 'worker-%s:%s\n' "$id" "$password" >> "$out/credentials.txt"
    sed "${paths[@]}" -e "s|worker-CHANGE-ID|worker-$id|" -e "s|CHANGE-ME|$password|" \
        "$here/worker-auth.json5" > "$out/worker-$id.json5"
    rules+="      { id: \"worker-$id\", messages: [\"liveliness_token\", \"declare_queryable\", \"query\", \"reply\"],"
    rules+=" flows: [\"ingress\", \"egress\"], permission: \"allow\","
    rules+=" key_exprs: [\"farm/workers/$id\", \"farm/workers/$id/*\", \"farm/jobs/$id/**\"] },\n"
    subjects+="      { id: \"worker-$id\", usernames: [\"worker-$id\"] },\n"
    policies+="      { id: \"worker-$id\", rules: [\"worker-$id\"], subjects: [\"worker-$id\"] },\n"
done
sed "${paths[@]}" \
    -e "s|^ *// @WORKER_RULES@.*|${rules%\\n}|" \
    -e "s|^ *// @WORKER_SUBJECTS@.*|${subjects%\\n}|" \
    -e "s|^ *// @WORKER_POLICIES@.*|${policies%\\n}|" \
    "$here/router-auth.json5" > "$out/router-auth.json5"
# the stack: one login per process, each with its own password
: > "$out/stack/credentials.txt"
for identity in $identities; do
    password="$(openssl rand -hex 16)"
    printf '%s:%s\n' "$identity" "$password" >> "$out/stack/credentials.txt"
    cat > "$out/stack/$identity.json5" <<JSON5
// Zenoh login of "$identity" on the stack router (make-secrets.sh); for zenoh-bridge-ros2dds
// copy transport.auth and transport.link.tls into its config.
{
  transport: {
    auth: { usrpwd: { user: "$identity", password: "$password" } },
    link: { tls: { root_ca_certificate: "$out/ca.pem" } },
  },
}
JSON5
done
echo "make-secrets.sh: wrote the stack's logins ($(echo $identities | wc -w) identities) to $out/stack"
echo "make-secrets.sh: wrote CA, router certificate ($san), logins for the tuner and worker(s)" \
    "${workers[*]}, and configs to $out"
