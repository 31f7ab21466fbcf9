"""Names shared by the glue, its panel and its tests: operator ids, the colour
attribute, datablock names and the render engines the panel appears for."""

ATTRIBUTE = "waxwork_radiance"
MATERIAL = "Waxwork"
TRANSFER_GROUP = "Waxwork Transfer"
TRANSFER_MODIFIER = "Waxwork Transfer"
CARRIER_PREFIX = ".waxwork carrier "

OT_MAKE_TRANSLUCENT = "waxwork.make_translucent"
OT_UPDATE = "waxwork.update"
OT_REMOVE = "waxwork.remove"

# EEVEE is BLENDER_EEVEE_NEXT in 4.2-4.5 and BLENDER_EEVEE in 5.x; the material
# is an emission and a glossy lobe, so Cycles shows the same picture.
COMPAT_ENGINES = {"BLENDER_EEVEE_NEXT", "BLENDER_EEVEE", "CYCLES"}
