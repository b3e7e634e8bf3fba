"""Exception types, one per kind of user mistake. Messages name the path or field and the fix."""


class GSFFError(Exception):
    """Base class of every error this package raises on purpose."""


class InputFileError(GSFFError, ValueError):
    """A user's input file is missing, truncated, of an unknown format or holds bad values."""


class InvalidGaussiansError(GSFFError, ValueError):
    """A set of Gaussians has non-finite values, zero quaternions or fields of inconsistent length."""


class UnsupportedCameraError(GSFFError, ValueError):
    """A camera model this package cannot use (or cannot undistort)."""


class NameMismatchError(GSFFError, ValueError):
    """Image names in two inputs do not match (a query list and its images, results and ground truth)."""


class FrameMismatchError(GSFFError, ValueError):
    """Gaussians and COLMAP cameras clearly live in different coordinate frames."""


class ImageMismatchError(GSFFError, ValueError):
    """Training images that do not show what the COLMAP model and the Gaussians do (another scene's photos under
    the model's names, or the names shuffled)."""


class MapFormatError(GSFFError, ValueError):
    """A map folder is incomplete, of another version, or made with another feature extractor."""


class InvalidConfigError(GSFFError, ValueError):
    """A build or localization setting out of its valid range (names the setting and the valid range)."""


class OutputExistsError(GSFFError, FileExistsError):
    """An output path already exists and the caller did not ask to overwrite it."""


class InvalidViewError(GSFFError, ValueError):
    """A view's intrinsics, pose or size cannot be rasterized (non-finite, skewed, not a rotation, size <= 0)."""


class ExtractorError(GSFFError, ValueError):
    """An unknown feature extractor name, or an extractor whose weights are missing from the installation."""


class OutputPathError(GSFFError, ValueError):
    """An output path that cannot be written: an unwritable or missing parent, a name too long, a dangling link,
    a path under a regular file, or a path that is, holds or lies inside one of the run's inputs."""
