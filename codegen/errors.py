"""The one exception type of the codegen package."""


class CodegenError(RuntimeError):
    """Export, compilation or on-interpreter measurement of a model failed."""
