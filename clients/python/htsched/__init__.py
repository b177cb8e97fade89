"""Python client of htsched, the drift-aware hyperparameter scheduler for RL trainers.

::

    from htsched import Client

    c = Client("http://127.0.0.1:8080")
    s = c.create_session(config={"preset": "robust", "w1": 200, "w2": 400, "h": 100})
    out = s.post_transitions(s=states, a=actions, r=rewards, s_next=next_states)
    lr = out["schedule"]["eta"]

See ``README.md`` for the trainer loop, errors and retry semantics.
"""

__version__ = "0.1.0"

from .errors import (  # noqa: E402
    BadRequest,
    Conflict,
    ConnectionFailed,
    HtschedError,
    InvalidInput,
    NotFound,
    PayloadTooLarge,
    RateLimited,
    ServerError,
    ServiceUnavailable,
    UnsupportedMediaType,
    Unprocessable,
)
from .client import DEFAULT_URL, CertificateResult, Client, Session  # noqa: E402

__all__ = [
    "Client",
    "Session",
    "CertificateResult",
    "DEFAULT_URL",
    "HtschedError",
    "BadRequest",
    "NotFound",
    "Conflict",
    "PayloadTooLarge",
    "UnsupportedMediaType",
    "Unprocessable",
    "InvalidInput",
    "RateLimited",
    "ServiceUnavailable",
    "ServerError",
    "ConnectionFailed",
    "__version__",
]
