"""Helpers every stage uses: atomic writes (:mod:`coral.common.atomic`) and
progress lines (:mod:`coral.common.progress`)."""
