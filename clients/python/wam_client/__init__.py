"""Python robot client of the WAM runtime (see the README's "Python client" section)."""

from .abi import HEADERS, FrameHeader, HeadOutputHeader, KvHeader
from .broker import ActionChunkBroker
from .client import PROMPT_TEMPLATE, KvCache, LoanedFrame, Output, WamClient, WamClientError

__all__ = [
    "ActionChunkBroker",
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
]
