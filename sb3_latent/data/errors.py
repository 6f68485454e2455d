"""The data layer's one error type (its own module so the space helpers can raise it too)."""


class DatasetError(ValueError):
    """A dataset cannot be used as it is (empty, NaN, actions outside the space, wrong spaces)."""
