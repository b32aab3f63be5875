#!/bin/sh
# What the official nginx image's entrypoint does before `nginx -g 'daemon off;'`, the parts
# docker-compose.yml's proxy relies on:
#   NGINX_ENTRYPOINT_LOCAL_RESOLVERS set: NGINX_LOCAL_RESOLVERS = the nameservers of
#     /etc/resolv.conf (15-local-resolvers.envsh);
#   every $NGINX_ENVSUBST_TEMPLATE_DIR/**/*$NGINX_ENVSUBST_TEMPLATE_SUFFIX (default
#     /etc/nginx/templates, .template) rendered by envsubst into $NGINX_ENVSUBST_OUTPUT_DIR
#     (/etc/nginx/conf.d) without the suffix, substituting only the environment variables
#     whose names match the regular expression NGINX_ENVSUBST_FILTER (every one without it),
#     so that nginx's own $variables stay (20-envsubst-on-templates.sh).
set -eu

if [ "$1" = nginx ] || [ "$1" = nginx-debug ]; then
  if [ -n "${NGINX_ENTRYPOINT_LOCAL_RESOLVERS:-}" ]; then
    NGINX_LOCAL_RESOLVERS=$(awk 'BEGIN{ORS=" "} $1=="nameserver" {if ($2 ~ ":") {print "["$2"]"} else {print $2}}' /etc/resolv.conf)
    NGINX_LOCAL_RESOLVERS="${NGINX_LOCAL_RESOLVERS% }"
    export NGINX_LOCAL_RESOLVERS
    echo "$0: NGINX_LOCAL_RESOLVERS=$NGINX_LOCAL_RESOLVERS"
  fi
  template_dir="${NGINX_ENVSUBST_TEMPLATE_DIR:-/etc/nginx/templates}"
  suffix="${NGINX_ENVSUBST_TEMPLATE_SUFFIX:-.template}"
  output_dir="${NGINX_ENVSUBST_OUTPUT_DIR:-/etc/nginx/conf.d}"
  filter="${NGINX_ENVSUBST_FILTER:-}"
  # shellcheck disable=SC2016
  defined_envs=$(printf '${%s} ' $(awk "END { for (name in ENVIRON) { print ( name ~ /${filter}/ ) ? name : \"\" } }" </dev/null))
  if [ -d "$template_dir" ]; then
    find "$template_dir" -follow -type f -name "*$suffix" -print | while read -r template; do
      relative_path="${template#"$template_dir/"}"
      output_path="$output_dir/${relative_path%"$suffix"}"
      mkdir -p "$(dirname "$output_path")"
      echo "$0: rendering $template to $output_path"
      envsubst "$defined_envs" <"$template" >"$output_path"
    done
  fi
fi

exec "$@"
