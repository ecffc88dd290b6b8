"""Model forms: how the lifted step depends on z and v (linear, bilinear), behind one interface."""
from .base import FORM_REGISTRY, ModelForm, make_form
from .bilinear import BilinearForm
from .linear import LinearForm

__all__ = ["ModelForm", "LinearForm", "BilinearForm", "FORM_REGISTRY", "make_form"]
