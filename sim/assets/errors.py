"""Errors raised by the asset pipeline; each message names the file or object at fault."""


class AssetError(RuntimeError):
    """A source or installed asset is missing, truncated or not what it claims to be."""


class AssetNotInstalledError(AssetError):
    """An object was requested that has not been imported into the asset cache."""


class DownloadError(AssetError):
    """The official YCB archives could not be fetched."""
