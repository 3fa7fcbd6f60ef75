"""The image's HEALTHCHECK: GET /readyz on the server's own HTTP port (D3P_HTTP_PORT, default 8000),
over TLS when the server serves TLS (D3P_TLS_CERT set). A loopback probe of this container's own
server: the certificate is not checked, since it names the service's public host, not 127.0.0.1."""

import os
import ssl
import sys
import urllib.request

port = os.environ.get("D3P_HTTP_PORT") or "8000"
context = None
if os.environ.get("D3P_TLS_CERT"):
    context = ssl.create_default_context()
    context.check_hostname = False
    context.verify_mode = ssl.CERT_NONE
url = f"{'https' if context else 'http'}://127.0.0.1:{port}/readyz"
try:
    with urllib.request.urlopen(url, timeout=2, context=context) as r:
        sys.exit(0 if r.status == 200 else 1)
except OSError:
    sys.exit(1)
