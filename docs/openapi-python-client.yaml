# Configuration of openapi-python-client for hitchfit's OpenAPI document (docs/report-schema.md):
#   openapi-python-client generate --url http://127.0.0.1:8000/openapi.json \
#       --config docs/openapi-python-client.yaml --meta none
# The generator reads only JSON, text/* and octet-stream bodies: the plots' media types are
# read as bytes (the generated functions return a File whose payload is the PNG or SVG).
project_name_override: hitchfit-client
package_name_override: hitchfit_client
post_hooks: []
content_type_overrides:
  image/png: application/octet-stream
  image/svg+xml: application/octet-stream
