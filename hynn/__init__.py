"""The composition root: the ``hynn`` command that ties the four packages together."""
