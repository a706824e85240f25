"""Test data with known answers: synthetic cohorts (``synthetic``), CT-like phantoms of bare rods
(``phantoms``) and post-operative CT phantoms with screws, tulips and cross-links (``postop``).

Like ``numpy.testing`` or ``skimage.data``: a user can import these to try the tool or to test
their own code against known centre lines; the pipeline never imports them.
"""
