"""The place-recognition pipeline as stages, one module each (model/recognition/recognizer.py composes
them), configured by named profiles (config.py); the service and ``cctnet eval`` both drive it."""

from model.recognition.config import DEFAULT_PROFILE, PROFILES, RecognizerConfig, profile_config
from model.recognition.interfaces import DescriptorIndex, KeyframeSource, Match, Query, Recognition
from model.recognition.recognizer import Recognizer

__all__ = ["DEFAULT_PROFILE", "PROFILES", "DescriptorIndex", "KeyframeSource", "Match", "Query",
           "Recognition", "RecognizerConfig", "Recognizer", "profile_config"]
