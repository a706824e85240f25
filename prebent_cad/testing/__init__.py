"""Test data with known answers: synthetic cohorts (``synthetic``) and CT-like phantoms (``phantoms``).

Like ``numpy.testing`` or ``skimage.data``: a user can import these to try the tool or to test
their own code against known centre lines; the pipeline never imports them.
"""
