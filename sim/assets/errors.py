"""Errors raised by the asset pipeline; each message names the file or object at fault."""


class AssetError(RuntimeError):
    """A source or installed asset is missing, truncated or not what it claims to be."""


class AssetNotInstalledError(AssetError):
    """An object was requested that has not been imported into the asset cache."""


class DownloadError(AssetError):
    """The official YCB archives could not be fetched."""


INSTALL_HINT = (
    "Install the YCB meshes first:\n"
    "    python -m sim.assets install --from DIR   (DIR holds <key>/google_16k/textured.obj, e.g. a YCB download)\n"
    "    python -m sim.assets download             (when online)"
)
