BunfamiliarityJ õTB°
4G\G`ÁíÔNGŒÄ¦Á'*cGK..BïêgG