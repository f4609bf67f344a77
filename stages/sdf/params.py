"""The sdf stage's parameters: one frozen dataclass, passed as it is to the network, the warm start
and the loop (nothing is copied into other config objects). Defaults are the quick (2-core CPU)
profile; pipeline.yaml's ``paper`` profile gives the paper's sizes."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class Params:
    # -- budget and batch -------------------------------------------------------------------------
    iterations: int = 600
    """Volume-rendering steps after the warm start (the lr schedule is laid over them)."""
    rays: int = 512
    """Rays per step (a quarter from background pixels inside the sphere when masks exist)."""
    n_coarse: int = 32
    """Gradient-free samples per ray that locate the surface (paper: 64)."""
    n_importance: int = 16
    """Importance samples per ray near the surface, with gradients (paper: 64)."""
    n_extra: int = 8
    """Stratified samples per ray with gradients, so free space keeps being seen."""
    eik_points: int = 256
    """Random points in the sphere per step for the Eikonal term (besides the ray samples)."""
    # -- optimiser ----------------------------------------------------------------------------------
    lr_mlp: float = 2e-3
    """Adam lr of the MLPs, U-Net and s."""
    lr_planes: float = 3e-2
    """Adam lr of the coarse triplane features."""
    lr_fine: float = 1e-2
    """Adam lr of the fine plane levels."""
    warmup_frac: float = 0.03
    """Share of the budget for linear lr warm-up."""
    lr_min_frac: float = 0.05
    """Final lr as a share of the base lr (cosine decay)."""
    anneal_frac: float = 0.1
    """Share of the budget over which NeuS cos annealing goes 0 -> 1 (0 after a warm start: no annealing)."""
    render_geometry_lr: float = 1.0
    """Scale of the geometry's lr (SDF MLP, planes, U-Net, s) in the rendering steps after a warm start: below 1 the rendering losses refine the warm start's surface instead of re-shaping it (the colours keep the full lr)."""
    render_geometry_ramp: int = 0
    """Rendering steps after a warm start over which the geometry's lr ramps linearly up from 0 while the colours learn at the full lr (0 = no ramp): an untrained colour head cannot shock the warm start's surface and s."""
    color_warmup: int = 0
    """Rendering steps, after a warm start, in which only the colour head (and background) learn while the warm start's surface and s are held, so untrained colours do not blur s (part of ``iterations``)."""
    coarse_to_fine_frac: float = 0.5
    """Share of the geometric warm start (or of the budget, without one) over which the fine levels open one by one."""
    # -- loss weights (Eq. 9) -----------------------------------------------------------------------
    w_eikonal: float = 0.1
    """lambda_Eik (Eq. 9)."""
    w_depth: float = 1.0
    """lambda_depth (Eq. 9), confidence-weighted MSE of z-depth in unit-frame units."""
    depth_conf_min: float = 0.0
    """Depth pixels below this confidence leave the depth loss (0 = every pixel, weighted by its confidence); 0.5 keeps what the depth stage found consistent across views and drops its hole fill, as the warm start's tsdf_conf_min does."""
    depth_robust_rel: float = 0.0
    """Scale of the depth loss's Cauchy form as a share of the prior's depth (0 = the square of Eq. 12): an error beyond it pulls on the surface less and less, so a plane-sweep outlier cannot drag the density along its ray (the depth stage's own consistency tolerance, check_rel, is 0.01)."""
    w_mask: float = 0.1
    """Weight of the mask BCE (only with masks)."""
    w_tsdf_hinge: float = 0.0
    """Weight of the warm start's sign in the rendering phase, off its fused band (0 = off): where the fusion says free or solid beyond the truncation (the masks' carve, tsdf_open_free's unseen free space, the inside of a solid), f stays on that side, so the field cannot drift back into what no view looks at (an unseen bottom's extrusion, a lattice's holes) while the rendering losses refine the band."""
    w_curvature: float = 0.0
    """Weight of Neuralangelo's curvature term (0 = off): the mean |Laplacian of f| by central differences one finest-level cell apart, at eik_points points near the surface in both phases (the warm start's fused band, the rendered rays' expected surface points). It damps the cell-scale ripple the fine levels fit to depth noise; a smooth surface of curvature radius r costs 2 / r."""
    w_patch: float = 0.5
    """Weight of the SparseNeuS patch NCC loss (0 = off): the multi-view photo-consistency that moves the surface past the fused depth."""
    patch_size: int = 5
    """k of the k x k patches of the patch loss."""
    patch_rays: int = 1024
    """Foreground rays per step for the patch loss, a batch of their own: their surface points come from gradient-free samples and one Newton step, so each costs one SDF evaluation with gradients."""
    patch_samples: int = 16
    """Gradient-free samples per patch ray where its surface point is searched, drawn as the coarse pass draws its own (through the occupied cells). On the demo's fitted field (s 400, 8,192 rays) 16 put 97.1 % of the rays at the crossing that 128 find (98.7 % find one), 32 (n_coarse, the number before) 98.0 %, at twice the cost. With the background model patch_samples_nerf applies instead."""
    patch_samples_nerf: int = 32
    """patch_samples in its place with the background model (``background: nerf``, photos without masks), whose rays cross a sphere full of table, floor and room rather than one object on black: DTU scan24 without masks 17.39 dB held out at 16 samples (s fell to 26 and the renders were a fog), 20.34 dB at 32 (2026-12-24, one fit each on the same upstream)."""
    # -- representation -----------------------------------------------------------------------------
    plane_res: int = 64
    """Resolution R of the paper's triplane (3 x R x R x C), the level fused with the wavelet planes by the U-Net."""
    plane_channels: int = 16
    """Channels C of the paper's triplane."""
    fine_levels: tuple[int, ...] = (128, 256, 512)
    """Resolutions of the fine plane levels beside the triplane (empty = the paper's triplane only)."""
    fine_channels: int = 4
    """Channels per plane of each fine level."""
    fine_combine: Literal["concat", "product"] = "concat"
    """How a fine level's three plane features meet: concatenated, or multiplied channel by channel (K-Planes)."""
    unet_base: int = 12
    """Channels of the U-Net's first level (x2 per level, capped at x4)."""
    hidden: int = 64
    """Width of the SDF MLP."""
    sdf_layers: int = 2
    """Hidden layers of the SDF MLP."""
    color_hidden: int = 64
    """Width of the colour MLP."""
    color_layers: int = 2
    """Hidden layers of the colour MLP."""
    feature_dim: int = 32
    """Feature vector from the SDF MLP to the colour head."""
    pe_freqs: int = 6
    """Positional-encoding frequencies of x."""
    dir_freqs: int = 4
    """Positional-encoding frequencies of the view direction."""
    init_radius: float = 0.5
    """Radius of the geometric-init sphere (unit frame)."""
    wavelet_stride: int = 2
    """Pixel stride when back-projecting depth for the wavelet splat."""
    wavelet_lookup: Literal["splat", "pixel", "splat+pixel"] = "splat"
    """How Z_wave reaches the SDF: the paper's Eq. 6 splat on the triplane (fused by the U-Net); our depth-aware pixel-aligned lookup (Z_wave averaged over the training views whose prior depth at x's pixel is within pixel_band of x's depth, plus a coverage channel; read beside the planes); or both."""
    pixel_band: float = 0.02
    """Width (unit-frame distance, the scene's radius is 1) of the depth agreement that lets a view count in the pixel lookup."""
    wavelet_fine_res: int = 0
    """Resolution of a frozen plane level with the Eq. 6 splat of Z_wave, a coverage channel and the rim cells cleaned, read beside the fine levels (0 = off)."""
    # -- background outside the bounding sphere ---------------------------------------------------
    background: Literal["auto", "constant", "nerf"] = "auto"
    """What rays see beyond the unit sphere: one learned colour (turntable on black, masked objects), a NeRF on the inverted sphere (x/|x|, 1/|x|) composited behind the SDF (photos of a room, a street, the sky), or auto: nerf unless the masks are the user's or found a dark backdrop."""
    bg_samples: int = 16
    """Background samples per ray, evenly spaced in 1/|x| from the sphere out to infinity."""
    bg_hidden: int = 128
    """Width of the background NeRF."""
    bg_layers: int = 3
    """Hidden layers of the background NeRF's trunk."""
    bg_freqs: int = 6
    """Positional-encoding frequencies of the background's inverted-sphere coordinates (NeRF++ uses 10)."""
    bg_plane_res: int = 0
    """Resolution of texture planes over the background's contracted coordinates, read by its trunk in the colour refinement only (0 = none, the MLP alone; the fit's geometry phases never read them). At 512, one fit each on the same geometry (2026-12-24): fox 21.337 -> 21.412 dB, demo_room 27.348 -> 27.334 dB, so they are off by default; read in every phase they sharpened the fox's wallpaper (background pixels 21.13 -> 21.51 dB) but changed the fit's surface."""
    bg_plane_channels: int = 8
    """Channels per background plane."""
    # -- colour refinement on the fitted surface -----------------------------------------------------
    color_refine: Literal["auto", "on", "off"] = "auto"
    """Colour steps after the fit, on the frozen surface (only the colour head, the appearance planes and the background learn): on, off, or auto: on with the background model (photos without masks, where the whole image is the target), off for masked objects (their product is the mesh)."""
    color_steps: int = 300
    """Steps of the colour refinement, when it is on (after ``iterations``; part of the fit's checkpointed counter)."""
    color_rays: int = 2048
    """Rays per colour step (cheap: no gradient reaches the SDF, so no second derivatives and no Eikonal points)."""
    appearance_res: int = 512
    """Resolution of the appearance planes (TensoRF-style colour-only triplane, 0 = none) that the colour refinement adds to the colour head: they hold texture at about pixel scale, which the SDF's 32-d feature vector does not."""
    appearance_channels: int = 8
    """Channels per appearance plane."""
    lr_appearance: float = 1e-2
    """Adam lr of the appearance planes."""
    # -- geometric warm start -----------------------------------------------------------------------
    warm_start: bool = True
    """Fit the SDF to a TSDF fused from the confident depth maps before volume rendering."""
    warm_steps: int = 1000
    """Steps of the warm-start regression."""
    warm_points: int = 16384
    """Points per warm-start step (near the fused surface, in free space and inside the visual hull)."""
    tsdf_voxels: int = 256
    """TSDF voxels per axis over the unit cube [-1, 1]^3 (Open3D UniformTSDFVolume)."""
    tsdf_trunc_voxels: float = 4.0
    """TSDF truncation in voxels."""
    tsdf_behind_voxels: float = 0.0
    """How far behind its depth (voxels) a view still speaks for a voxel of the warm-start TSDF (0 = the truncation, Open3D's symmetric band); less keeps a part thinner than the band from fattening on its far side."""
    tsdf_hull_views: int = 0
    """Visual-hull carving of the fused band (0 = off): an observed voxel that at least this many training views see on a background pixel of their mask (eroded by tsdf_hull_erode_px) becomes free (+1), so a part the plane sweep fattened keeps its silhouette's width (only with masks that outline the object)."""
    tsdf_hull_erode_px: int = 1
    """Pixels by which the masks' background shrinks before it carves (a mask's rim pixel does not carve)."""
    tsdf_free_views: int = 0
    """Inside the masks' visual hull, a voxel that the fused depth sees as free beyond the truncation counts as free only when at least this many training views see it so (0 = off); fewer: unobserved, so solid unless tsdf_open_free opens it. One depth pixel that overshot (flat texture) otherwise hollows a streak through a solid body."""
    tsdf_open_free: int = 0
    """With masks that outline the object: an unobserved, uncarved voxel from which at least this many of the six axis directions reach the masks' free space (a carved voxel, or the volume's edge) before any fused voxel is free, not solid (0 = off: all such voxels are solid). What hangs under an unseen bottom opens; a solid body's interior, open at most through its unseen bottom, stays solid."""
    tsdf_conf_min: float = 0.5
    """Depth pixels below this confidence are not fused."""
    warm_inv_s: float = 200.0
    """NeuS sharpness s when volume rendering starts after a warm start (the surface is already there)."""
    s_from: Literal["all", "color"] = "all"
    """Which rendering losses move the NeuS sharpness s: all (NeuS), or the colour and patch terms only, s held constant in the mask and depth terms (they still shape the surface): their rays that disagree with it (a thin part not grown yet, a bad prior depth) otherwise blur s, and with it the whole surface (at the warm start's end on the tower they pushed s down, the colour was neutral)."""
    s_floor: float = 400.0
    """Lowest NeuS sharpness s in the rendering phase after a warm start (0 = none; a fit without one is not floored), where s also starts when above warm_inv_s: after each step a learned s below it is set back to it, while s still rises above it freely. A ray through a part t thick reaches at most 1 - sigmoid(-s t / 2) opacity: at 400 a part 2 % of the radius thick is 98 % opaque, at the s of about 100 the rendering losses otherwise drive it to, 73 %, and the fit erased the chair's spindles to make it so (2026-12-24: chair 1.130 -> 0.754 % over two seeds; creature, cow, tower, bunny, demo within +-5 %; the column 0.809 -> 0.914 %, one seed). With the background model s_floor_nerf applies instead."""
    s_floor_nerf: float = 0.0
    """s_floor in its place with the background model (``background: nerf``, photos without masks; 0 = no floor). There the floor held s up while the surface was still wrong (2026-12-24, one seed each, floor 400 against none: DTU scan24 without masks 18.12 -> 20.51 dB held out, demo_room 26.67 -> 27.57 dB and chamfer 0.480 -> 0.358 %, fox 20.26 -> 20.55 dB)."""
    # -- Table 3 ablation switches ------------------------------------------------------------------
    no_triplane: bool = False
    """Ablation: MLP on PE(x) only (no planes of any level, hence no wavelet planes)."""
    no_wavelet: bool = False
    """Ablation: triplane only, no projected wavelet features."""
    single_scale_wavelet: bool = False
    """Ablation: only the finest-scale wavelet features (needs per-scale maps in the features)."""
    no_unet: bool = False
    """Ablation: plain concat [F; Z], no U-Net fusion."""
    no_ce: bool = False
    """Ablation: L1 colour/mask losses instead of cross-entropy."""
    no_depth: bool = False
    """Ablation: no depth prior at all (no depth loss and no warm start)."""
    no_eikonal: bool = False
    """Ablation: no Eikonal loss."""
    # -- bookkeeping --------------------------------------------------------------------------------
    holdout_every: int = 8
    """Hold out every N-th view (index % N == N // 2) for PSNR; 0 = train on all."""
    heldout_scale: float = 0.5
    """Resolution scale of the held-out renders."""
    seed: int = 0
    """Seed of the init and of every random draw of the loop."""
    checkpoint_every: int = 100
    """Steps between checkpoints."""
    normal_grad: bool = False
    """Let the losses reach the geometry through the normals at every ray sample too (NeuS cosine, colour head): second derivatives everywhere, ~3x the cost of a step; off, the Eikonal points carry them. A fit without a warm start needs it for its colours (the shading then shapes the surface); after the warm start it does not pay."""
    bf16: bool = False
    """Run the SDF and colour MLPs of the fit under bfloat16 autocast where the device has native bfloat16 (CPU AVX512-BF16 / AMX, CUDA; fp32 elsewhere): faster, less precise on thin parts; sums, the NeuS alpha, held-out renders and meshing stay fp32."""
    threads: int = 1
    """torch CPU threads (0 = torch's default; 1 ran faster than 2 on a shared 2-core machine)."""

    @property
    def use_wavelet(self) -> bool:
        return not (self.no_wavelet or self.no_triplane)

    @property
    def wavelet_splat(self) -> bool:
        """Z_wave splatted on the triplane (the paper's Eq. 6 path)."""
        return self.use_wavelet and self.wavelet_lookup != "pixel"

    @property
    def wavelet_pixel(self) -> bool:
        """Z_wave read by the pixel-aligned lookup."""
        return self.use_wavelet and "pixel" in self.wavelet_lookup

    @property
    def wavelet_fine(self) -> int:
        """Resolution of the fine wavelet splat level in use (0 = none)."""
        return self.wavelet_fine_res if self.use_wavelet else 0

    @property
    def floor_s(self) -> float:
        """The floor on s that applies: s_floor, or s_floor_nerf with the background model."""
        return self.s_floor_nerf if self.background == "nerf" else self.s_floor

    @property
    def search_samples(self) -> int:
        """The patch rays' surface-search samples that apply: patch_samples, or patch_samples_nerf with the background model."""
        return self.patch_samples_nerf if self.background == "nerf" else self.patch_samples

    @property
    def refine_steps(self) -> int:
        """Colour-refinement steps after the fit (0 = none); auto counts as on with the background NeRF."""
        on = self.color_refine == "on" or (self.color_refine == "auto" and self.background == "nerf")
        return self.color_steps if on else 0

    @property
    def fine(self) -> tuple[int, ...]:
        """The fine levels in use (none without planes)."""
        return () if self.no_triplane else tuple(self.fine_levels)
