"""The one exception hierarchy of the domain; services map it to HTTP and gRPC codes at the edges."""


class EgoAvatarError(Exception):
    """Base of every error egoavatar raises on purpose."""


class InvalidInputError(EgoAvatarError, ValueError):
    """The caller sent something unusable (bad shape, NaN, unknown name, corrupt file)."""


class ArtifactError(InvalidInputError):
    """A stored artifact (character file, avatar bundle, model) is missing, corrupt or incompatible."""


class CharacterFileError(ArtifactError):
    """A character file cannot be read: wrong format, truncated, missing fields or newer schema."""


class BundleError(ArtifactError):
    """An avatar bundle is missing a component or a component's hash does not match its manifest."""


class NotFoundError(InvalidInputError):
    """A named thing (subject, avatar, pose, job) does not exist."""


class DependencyMissingError(EgoAvatarError):
    """An optional extra (e.g. ``.[studio]`` for anny) is needed for this command."""


class InternalError(EgoAvatarError, RuntimeError):
    """A bug or an unexpected failure inside egoavatar."""
