"""Files in and out: SemanticKITTI sequences, KITTI/TUM poses, PLY point clouds, meshes, atomic writes.

Every reader raises `mapping.io.errors.DataError` naming the file and the problem; every writer goes
through `mapping.io.atomic`, so a crashed run never leaves half a file.
"""
