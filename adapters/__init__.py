"""Every outside format: 3DGS files (Inria PLY, gsplat, nerfstudio), COLMAP models, images, hloc files."""

from .alignment import AlignmentReport, check_alignment
from .colmap import load_views, read_reconstruction, views_from_reconstruction, write_colmap_model
from .gaussians_io import load_gaussians
from .gsplat import read_gsplat
from .hloc_io import read_query_list, read_results, write_query_list, write_results
from .images import load_image, read_image, read_rgb
from .nerfstudio import read_nerfstudio, similarity_transform
from .ply import read_ply, write_ply
from .points_init import gaussians_from_points3d

__all__ = [
    "AlignmentReport",
    "check_alignment",
    "gaussians_from_points3d",
    "load_gaussians",
    "load_image",
    "load_views",
    "read_gsplat",
    "read_image",
    "read_nerfstudio",
    "read_ply",
    "read_query_list",
    "read_reconstruction",
    "read_results",
    "read_rgb",
    "similarity_transform",
    "views_from_reconstruction",
    "write_colmap_model",
    "write_ply",
    "write_query_list",
    "write_results",
]
