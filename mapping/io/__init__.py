"""Files in and out: SemanticKITTI sequences, KITTI/TUM poses, PLY point clouds, meshes, atomic writes.

Every reader raises `mosmap_common.DataError` naming the file and the problem; every writer goes
through `mosmap_common.atomic_path`, so a crashed run never leaves half a file.
"""
