"""Python robot client of the WAM runtime (see the README's "Python client" section)."""

from .abi import HEADERS, FrameHeader, HeadOutputHeader, KvHeader
from .broker import ActionChunkBroker
from .client import (
    DOMAIN_ENV,
    PROMPT_TEMPLATE,
    KvCache,
    LoanedFrame,
    Output,
    WamClient,
    WamClientError,
    domain_config,
)

__all__ = [
    "ActionChunkBroker",
    "DOMAIN_ENV",
    "FrameHeader",
    "HEADERS",
    "HeadOutputHeader",
    "KvCache",
    "KvHeader",
    "LoanedFrame",
    "PROMPT_TEMPLATE",
    "Output",
    "WamClient",
    "WamClientError",
    "domain_config",
]
