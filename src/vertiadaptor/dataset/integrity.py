"""A dataset store's integrity: ``verify`` reads everything in full through the store's own readers (so it and
every reader agree on what is damaged), ``repair`` drops what it found so ``collect`` and ``embed encode``
write it again (docs/data.md). A part of :class:`~vertiadaptor.dataset.store.DatasetStore`."""

from __future__ import annotations

import os

from ..errors import InputError


def _read_or_report(read, problems: dict[str, str], name: str):
    """``read()``, or None after recording why it failed as ``problems[name]``."""
    try:
        return read()
    except InputError as e:
        problems[name] = e.problem
    except Exception as e:  # zarr's own errors on broken metadata
        problems[name] = f"{type(e).__name__}: {e}"
    return None


class Integrity:
    """``verify`` and ``repair`` of ``DatasetStore``, on its readers (``world``, ``episode``, ``read_embeddings``),
    its folders and its writer lock and staging."""

    def verify(self) -> dict[str, dict[str, str]]:
        """Read every world, episode and cached embedding in full (checksums, missing chunks) and check what each
        names: an episode's world must be stored and sound, an embedding's episode too, with one code a pose.
        ``{"worlds" | "episodes" | "embeddings": {name: problem}}`` of what is damaged (embeddings as
        ``key/episode``): what :meth:`repair` drops, after which every reader (``info``, ``collect``) works."""
        damaged: dict[str, dict[str, str]] = {"worlds": {}, "episodes": {}, "embeddings": {}}
        worlds = self.world_hashes()
        for key in worlds:
            _read_or_report(lambda: self.world(key), damaged["worlds"], key)
        poses: dict[str, int] = {}  # sound episode -> its number of poses
        for folder in self._episode_folders():
            episode = _read_or_report(lambda: self.episode(folder.name), damaged["episodes"], folder.name)
            if episode is None:
                continue
            if episode.world in damaged["worlds"]:
                damaged["episodes"][episode.id] = f"its world {episode.world} is damaged"
            else:
                poses[episode.id] = len(episode.pose)
        for key in self.embedding_keys():
            for folder in sorted(p for p in (self.path / "embeddings" / key).iterdir() if p.is_dir()):
                name, episode_id = f"{key}/{folder.name}", folder.name
                codes = _read_or_report(lambda: self.read_embeddings(key, episode_id), damaged["embeddings"], name)
                if codes is None:
                    continue
                if episode_id in damaged["episodes"]:
                    damaged["embeddings"][name] = f"its episode {episode_id} is damaged"
                elif episode_id not in poses:
                    damaged["embeddings"][name] = f"its episode {episode_id} is not in the store"
                elif len(codes) != poses[episode_id]:
                    damaged["embeddings"][name] = f"{len(codes)} codes for the {poses[episode_id]} poses of its episode"
        self._world_cache.clear()
        return damaged

    def repair(self, damaged: dict[str, dict[str, str]]) -> None:
        """Drop what :meth:`verify` found damaged (with a damaged world its episodes, with a damaged episode its
        embeddings: verify lists them too), so ``collect`` (worlds, episodes) and ``embed encode`` (embeddings)
        write it again."""
        with self.writing():
            for episode_id in damaged["episodes"]:
                self.remove_episode(episode_id)
            for name in damaged["worlds"]:
                os.replace(self.path / "worlds" / name, self._stage(f"removed-world-{name}"))
            for name in damaged["embeddings"]:
                key, episode_id = name.split("/")
                folder = self.path / "embeddings" / key / episode_id
                if folder.exists():
                    os.replace(folder, self._stage(f"removed-emb-{key}-{episode_id}"))
