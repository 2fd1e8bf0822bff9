"""Every USD name usdrelight reads or authors, in one place.

Stages do not import each other: they talk through these attributes (declared and documented in
``schemas/usdRelight/schema.usda``). Keep the two in step.
"""

from __future__ import annotations

# --- schema types -----------------------------------------------------------------------------
LIGHT_PROBE = "RelightLightProbe"
CAPTURE_API = "RelightCaptureAPI"
MATERIAL_API = "RelightMaterialAPI"

# --- shared by probes and input views ---------------------------------------------------------
IMAGE = "relight:image"
COLOR_SPACE = "relight:colorSpace"
COLOR_SPACE_AUTO = "auto"

# --- RelightLightProbe: user input -------------------------------------------------------------
SPHERE_RADIUS = "relight:sphereRadius"
CAMERA_REL = "relight:camera"
SPHERE_CENTER_PIXEL = "relight:sphereCenterPixel"
SPHERE_RADIUS_PIXELS = "relight:sphereRadiusPixels"
SCENE_POINTS = "relight:correspondences:scenePoints"
IMAGE_POINTS = "relight:correspondences:imagePoints"
INPUT_VIEW_REL = "relight:inputView"
USAGE = "relight:usage"
USAGE_ESTIMATE = "estimate"
USAGE_RELIGHT = "relight"
REFLECTANCE = "relight:reflectance"

# --- RelightLightProbe: authored by calibrate --------------------------------------------------
CAMERA_DISTANCE = "relight:calibration:cameraDistance"
SPHERE_CENTER_STDDEV = "relight:calibration:sphereCenterStdDev"
RMS_ERROR = "relight:calibration:rmsError"
RESIDUALS = "relight:calibration:residuals"
INLIERS = "relight:calibration:inliers"
CALIBRATION_METHOD = "relight:calibration:method"
CALIBRATION_PREVIEW = "relight:calibration:preview"
ELLIPSE_ANGLE = "relight:calibration:sphereEllipse:angle"
ELLIPSE_AXES = "relight:calibration:sphereEllipse:axes"
ELLIPSE_CENTER = "relight:calibration:sphereEllipse:center"

# --- RelightLightProbe: authored by radiance ---------------------------------------------------
RADIANCE_LATLONG = "relight:radiance:latlong"
RADIANCE_POSITION_MAP = "relight:radiance:positionMap"
RADIANCE_DISTORTION = "relight:radiance:distortion"
RADIANCE_NAIVE_LATLONG = "relight:radiance:naiveLatlong"
RADIANCE_ATLAS = "relight:radiance:atlas"
RADIANCE_VALID_FRACTION = "relight:radiance:validFraction"
RADIANCE_DISTANT_FRACTION = "relight:radiance:distantFraction"
RADIANCE_MASKED_PHOTO_FRACTION = "relight:radiance:maskedPhotoFraction"
RADIANCE_KNOWN_TEXEL_FRACTION = "relight:radiance:knownTexelFraction"
#: Proxy meshes carrying the back-projected radiance (one variant per probe).
RADIANCE_SCOPE = "RelightRadiance"
RADIANCE_VARIANT_SET = "relightRadiance"
RADIANCE_VARIANT_NONE = "none"
RADIANCE_PROXY_API = "RelightRadianceProxyAPI"
RADIANCE_SOURCE_MESH = "relight:radiance:sourceMesh"
RADIANCE_PROBE_REL = "relight:radiance:probe"
RADIANCE_SOURCE_PRIMVAR = "primvars:relight:radianceSource"
RADIANCE_TRIANGLE_PRIMVAR = "primvars:relight:radiance"

# --- RelightCaptureAPI (input views) -----------------------------------------------------------
EXPOSURE = "relight:exposure"

# --- RelightMaterialAPI ------------------------------------------------------------------------
MATERIAL_CLUSTER = "relight:materialCluster"
ROLE = "relight:role"
ROLE_ESTIMATE = "estimate"
ROLE_NEUTRAL = "neutral"
ROLE_VIRTUAL = "virtual"

# --- authored by materials --------------------------------------------------------------------
MATERIAL_ESTIMATE_API = "RelightMaterialEstimateAPI"
ESTIMATE_HISTORY = "relight:estimate:history"
ESTIMATE_TRIANGLES = "relight:estimate:triangles"
ESTIMATE_CONVERGENCE_PLOT = "relight:estimate:convergencePlot"
ESTIMATE_ERROR_IMAGE = "relight:estimate:errorImage"
ESTIMATE_STATUS = "relight:estimate:status"
ESTIMATE_STATUS_ESTIMATED = "estimated"
ESTIMATE_STATUS_UNOBSERVED = "unobserved"
ESTIMATE_STATUS_UNEXPLAINED = "unexplained"
ALBEDO_PRIMVAR = "primvars:relight:albedo"
#: uniform int on estimated meshes of a scan: the estimation patch of each face (reflectance/patches.py);
#: absent where every triangle is its own patch
ESTIMATE_PATCH_PRIMVAR = "primvars:relight:estimatePatch"

# --- relighting (RelightLightingRigAPI by the user; the rest authored by relight) ----------------
LIGHTING_RIG_API = "RelightLightingRigAPI"
LIGHTING_API = "RelightLightingAPI"
RENDER_API = "RelightRenderAPI"
LIGHTING_VARIANT_SET = "lighting"
LIGHTING_SCOPE = "RelightLighting"
LIGHTING_RENDERS_SCOPE = "Renders"
LIGHTING_KIND = "relight:lighting:kind"
LIGHTING_KIND_PROBE = "probe"
LIGHTING_KIND_RIG = "rig"
LIGHTING_SOURCE = "relight:lighting:source"
#: asset: a probe lighting's distant radiance in every direction (EXR lat-long; the unseen sky filled)
LIGHTING_DISTANT_RADIANCE = "relight:lighting:distantRadiance"
LIGHTING_UNSEEN_SKY = "relight:lighting:unseenSky"  # token: how the unseen sky was filled ("fit"/"nearest")
#: the UsdLux DistantLight under RelightLighting: the compact source (a sun) the sphere did not see
LIGHTING_UNSEEN_SOURCE = "UnseenSource"
# A probe lighting as plain UsdLux / UsdPreviewSurface (usd/lighting_prims.py), under RelightLighting:
LIGHTING_ROLE_API = "RelightLightingRoleAPI"
LIGHTING_ROLE = "relight:lighting:role"  # token: which part of the lighting a prim is
LIGHTING_ROLE_DISTANT = "distantRadiance"  # the DomeLight of the distant radiance (unseen sky filled)
LIGHTING_ROLE_UNSEEN_SOURCE = "unseenSource"  # the DistantLight of a sun the sphere did not see
LIGHTING_ROLE_NEUTRAL = "neutralRadiance"  # the emissive mesh of the neutral surfaces' radiance
LIGHTING_ROLE_PROBE_DOME = "probeDome"  # the probe's whole lat-long from its centre (inactive)
LIGHTING_DISTANT_LIGHT = "DistantRadiance"  # prim names under RelightLighting
LIGHTING_NEUTRAL_RADIANCE = "NeutralRadiance"
LIGHTING_PROBE_DOME = "ProbeDome"
#: uniform int on the NeutralRadiance mesh: the capture's global id of each of its triangles (as the
#: relight stage numbered them; the bridge reports them in triangle-id renders)
LIGHTING_SOURCE_TRIANGLE_PRIMVAR = "primvars:relight:lighting:sourceTriangle"
RENDER_CAMERA = "relight:render:camera"
RENDER_IMAGE = "relight:render:image"
RENDER_PREVIEW = "relight:render:preview"
RENDER_SPP = "relight:render:spp"
RENDER_RESOLUTION = "relight:render:resolution"
SCORE_ERROR_IMAGE = "relight:score:errorImage"
SCORE_ERROR_PREVIEW = "relight:score:errorPreview"
#: relight:score:<surfaces>:<figure> for surfaces in ("estimated", "neutral").
SCORE_FIGURE = "relight:score:{surfaces}:{figure}"
SCORE_FIGURES = ("meanRelativeError", "p95RelativeError", "psnr")

# --- layer metadata (customLayerData keys) -----------------------------------------------------
WORKING_COLOR_SPACE_KEY = "relight:workingColorSpace"
PROVENANCE_KEY = "relight:provenance"

# --- refined meshes (materials stage; RelightRefinedMeshAPI in schemas/usdRelight/schema.usda)
REFINED_MESH_API = "RelightRefinedMeshAPI"
PARENT_FACE_PRIMVAR = "relight:parentFace"  # uniform int: the authored face of the source mesh
PARENT_TRIANGLE_PRIMVAR = "relight:parentTriangle"  # uniform int: its fan triangle (the proxies' k)
PARENT_BARYCENTRIC_PRIMVAR = "relight:parentBarycentric"  # faceVarying float3: weights of its corners

# --- RelightLightProbe: the sphere's reflectance as the radiance stage applied it ----------------
# (radiance/probe_reflectance.py; schemas/usdRelight/schema.usda documents each)
RADIANCE_REFLECTANCE = "relight:radiance:reflectance"  # color3f: F(0°) per channel
RADIANCE_REFLECTANCE_ETA = "relight:radiance:reflectanceEta"  # float3: fitted η per channel
RADIANCE_REFLECTANCE_KAPPA = "relight:radiance:reflectanceK"  # float3: fitted κ per channel
RADIANCE_REFLECTANCE_SOURCE = "relight:radiance:reflectanceSource"
REFLECTANCE_SOURCE_AUTHORED = "authored"  # relight:reflectance, constant
REFLECTANCE_SOURCE_ESTIMATED = "estimated"  # fitted to this probe and its input view
REFLECTANCE_SOURCE_POOLED = "pooled"  # fitted to all capture probes and their views
REFLECTANCE_SOURCE_ASSUMED = "assumed"  # nothing to estimate from: 1, with a warning
RADIANCE_REFLECTANCE_SAMPLES = "relight:radiance:reflectanceSamples"  # int: samples in the fit
RADIANCE_REFLECTANCE_ANGLE_RANGE = "relight:radiance:reflectanceAngleRange"  # float2: degrees fitted
RADIANCE_REFLECTANCE_PLOT = "relight:radiance:reflectancePlot"  # asset: PNG, ratios and curve
