"""Resolvers that trimesh asks for a mesh's referenced files (glTF buffers, OBJ materials,
textures): inside the loaded file's folder on disk, or inside the archive it came from."""

from __future__ import annotations

import os
import posixpath
import urllib.parse

import trimesh

from .open import Refused, inside, read_inside


class ArchiveResolver(trimesh.resolvers.Resolver):
    """The files of an archive (name -> bytes), for the member being loaded.

    A reference is looked up relative to that member's folder in the archive (trimesh's own
    ``ZipResolver`` looks from the top first, so ``big/model.gltf`` could read another model's
    buffer of the same name); absolute names, URLs and names that climb out of the archive are
    refused (:class:`UnsafeReference`, listed in ``refused``). Nothing outside is ever opened.
    """

    def __init__(self, files: dict, folder: str = "", refused: list | None = None):
        self.files = files
        self.folder = folder.strip("/")
        self.refused: list[str] = refused if refused is not None else []

    def namespaced(self, namespace: str) -> ArchiveResolver:
        return ArchiveResolver(self.files, self._path(namespace), self.refused)

    def _path(self, name) -> str:
        if isinstance(name, bytes):
            name = name.decode("utf-8", "replace")
        name = str(name).strip()
        absolute = name.startswith(("/", "\\", "~")) or name[1:2] == ":"
        if not name or absolute or "://" in name or name.startswith(("data:", "file:")):
            self.refused.append(name)
            raise UnsafeReference(f"refused to read {name!r}: not a name inside the archive")
        path = member_name(posixpath.join(self.folder, name))
        if path == ".." or path.startswith("../"):
            self.refused.append(name)
            raise UnsafeReference(f"refused to read {name!r}: outside the archive")
        return "" if path == "." else path

    def get(self, name: str) -> bytes:
        return _percent_decoded(self._get, name)

    def _get(self, name: str) -> bytes:
        path = self._path(name)
        if path not in self.files:
            raise FileNotFoundError(name)
        return self.files[path]

    def write(self, name: str, data) -> None:
        raise NotImplementedError("archives are read, not written")

    def keys(self):
        prefix = self.folder + "/" if self.folder else ""
        return [k[len(prefix) :] for k in self.files if k.startswith(prefix) and k != prefix]


def _percent_decoded(get, name):
    """``get(name)``, else ``get`` of ``name`` percent-decoded when that is another name.

    glTF URIs are RFC 3986 references: exporters write ``my%20buffer.bin`` for the file
    ``my buffer.bin``, and trimesh looks for the name as written (not found: the mesh failed to
    load). The name as written comes first (an OBJ's ``mtllib`` is a plain file name, and
    ``a%20b.mtl`` may be one); a decoded name gets the same checks (``%2e%2e/`` is ``../``).
    """
    try:
        return get(name)
    except FileNotFoundError:
        decoded = urllib.parse.unquote(name) if isinstance(name, str) else name
        if decoded == name or decoded != decoded.strip():  # (the resolvers strip a name)
            raise
        return get(decoded)


def member_name(name: str) -> str:
    """An archive member's name as bptdata keys it: POSIX separators (old Windows zippers
    write backslashes), ``./``, ``//`` and a leading ``/`` removed (``tar -C dir .`` stores
    ``./a.obj``); references are looked up the same way."""
    return posixpath.normpath(name.replace("\\", "/")).lstrip("/")


class UnsafeReference(ValueError):
    """A file referenced from a mesh (glTF buffer, OBJ mtllib, texture) lies outside its folder."""


class SafeResolver(trimesh.resolvers.FilePathResolver):
    """A trimesh resolver that reads only files inside the loaded file's directory.

    Absolute names, URLs, names that climb out with ``..`` and symlinks that point outside are
    refused (:class:`UnsafeReference`) and listed in ``refused``; nothing is opened for them.
    Unlike trimesh's own resolver it never falls back to the bare file name.
    """

    def __init__(self, source: str | os.PathLike, refused: list | None = None, root=None):
        super().__init__(os.fspath(source))
        self.root = os.path.realpath(root if root is not None else self.parent)
        self.refused: list[str] = refused if refused is not None else []

    def namespaced(self, namespace: str) -> SafeResolver:
        return SafeResolver(os.path.join(self.parent, namespace), self.refused, self.root)

    def check(self, name: str) -> str:
        """The real path ``name`` refers to, or :class:`UnsafeReference` (recorded)."""
        name = str(name).strip()
        bad = None
        if not name:
            bad = "empty name"
        elif "://" in name or name.startswith(("data:", "file:")):
            bad = "a URL"
        elif (
            os.path.isabs(name)
            or name.startswith(("~", "\\"))
            or (len(name) > 1 and name[1] == ":")
        ):
            bad = "an absolute path"
        else:
            try:
                real = os.path.realpath(os.path.join(self.parent, name), strict=False)
            except (OSError, RuntimeError, ValueError) as exc:
                bad = f"unresolvable ({type(exc).__name__})"
            else:
                if not inside(real, self.root):
                    bad = "outside the file's folder"
        if bad:
            self.refused.append(name)
            raise UnsafeReference(f"refused to read {name!r}: {bad}")
        return real

    def get(self, name: str):
        return _percent_decoded(self._get, name)

    def _get(self, name: str) -> bytes:
        real = self.check(name)
        try:  # checked again as opened: it may have been replaced since check() resolved it
            return read_inside(real, self.root)
        except Refused as exc:
            if exc.reason == "unsafe_reference":
                self.refused.append(name)
                raise UnsafeReference(
                    f"refused to read {name!r}: outside the file's folder"
                ) from None
            raise FileNotFoundError(f"{name} (not a regular file)") from None
        except OSError:
            raise FileNotFoundError(name) from None

    def keys(self):  # listing the folder is not needed to load a mesh
        return iter(())
