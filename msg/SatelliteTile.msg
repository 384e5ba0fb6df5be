# A georeferenced crop of the satellite / orthophoto raster.

# stamp: when it was cut; frame_id: the map frame.
std_msgs/Header header
# The crop; its rows run north to south as in the raster.
sensor_msgs/Image image
# Coordinate reference system of the geotransform (WKT or "EPSG:<code>").
string crs
# GDAL affine geotransform of the crop in crs units:
# x = gt[0] + col * gt[1] + row * gt[2];  y = gt[3] + col * gt[4] + row * gt[5].
float64[6] geotransform
# Ground sampling distance of the crop, metres per pixel.
float64 meters_per_pixel
# Centre of the crop in the map frame (ENU at the datum), metres.
float64 center_x_m
float64 center_y_m
# Angle from map east to the crop's column axis, radians (non-zero when the raster's CRS
# grid is rotated against the ENU frame, e.g. by the UTM meridian convergence).
float64 column_axis_yaw_rad
