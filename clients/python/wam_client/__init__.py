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
from .hub import HubFrame, HubPublisher, LoanedKv, kv_fingerprint

__all__ = [
    "ActionChunkBroker",
    "DOMAIN_ENV",
    "FrameHeader",
    "HEADERS",
    "HeadOutputHeader",
    "HubFrame",
    "HubPublisher",
    "KvCache",
    "KvHeader",
    "LoanedFrame",
    "LoanedKv",
    "PROMPT_TEMPLATE",
    "Output",
    "WamClient",
    "WamClientError",
    "domain_config",
    "kv_fingerprint",
]
