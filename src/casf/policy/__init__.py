"""Streaming flow policies: conditional stabilising flows, the velocity network, training and streaming inference."""

from casf.policy.config import SFPConfig
from casf.policy.controller import FlowController
from casf.policy.ensemble import PolicyEnsemble
from casf.policy.flows import first_order_hold, stabilising_flow_sample
from casf.policy.io import load_policy, save_policy
from casf.policy.sfp import StreamingFlowPolicy
from casf.policy.train import TrainResult, train_policy

__all__ = [
    "FlowController",
    "PolicyEnsemble",
    "SFPConfig",
    "StreamingFlowPolicy",
    "TrainResult",
    "first_order_hold",
    "load_policy",
    "save_policy",
    "stabilising_flow_sample",
    "train_policy",
]
