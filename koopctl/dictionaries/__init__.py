"""Lifts Ψ behind one interface: identity (DMD), polynomial and RBF (EDMD), neural (DKRC)."""
from .base import DICTIONARY_REGISTRY, Dictionary, dictionary_from_config
from .identity import Identity
from .neural import NeuralDictionary
from .polynomial import Polynomial
from .rbf import RBF

__all__ = ["Dictionary", "Identity", "Polynomial", "RBF", "NeuralDictionary", "DICTIONARY_REGISTRY",
           "dictionary_from_config"]
