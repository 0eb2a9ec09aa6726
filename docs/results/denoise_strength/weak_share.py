"""Share of an image's pixels whose texture is weak: a numpy copy of `guidance::reach::texture`
(7x7 mean |Sobel x| of the grey image, borders replicated) below `WEAK_TEXTURE` (4), with a
stdlib PNG reader (8-bit grey / RGB / RGBA). Usage: python3 weak_share.py IMAGE.png ... (needs numpy)."""
import zlib, struct, sys, numpy as np
def png(path):
    b=open(path,'rb').read(); i=8; idat=b''; 
    while i < len(b):
        n,t=struct.unpack('>I4s',b[i:i+8]); c=b[i+8:i+8+n]; i+=12+n
        if t==b'IHDR': w,h,bd,ct=struct.unpack('>IIBB',c[:10])
        elif t==b'IDAT': idat+=c
    ch={0:1,2:3,6:4}[ct]; raw=zlib.decompress(idat); st=w*ch; out=np.zeros((h,st),np.int32); prev=np.zeros(st,np.int32); p=0
    for y in range(h):
        f=raw[p]; line=np.frombuffer(raw[p+1:p+1+st],np.uint8).astype(np.int32); p+=1+st; cur=np.zeros(st,np.int32)
        for x in range(st):
            a=cur[x-ch] if x>=ch else 0; bb=prev[x]; c2=prev[x-ch] if x>=ch else 0
            if f==0: v=line[x]
            elif f==1: v=line[x]+a
            elif f==2: v=line[x]+bb
            elif f==3: v=line[x]+(a+bb)//2
            else:
                pa,pb,pc=abs(bb-c2),abs(a-c2),abs(a+bb-2*c2); pr=a if pa<=pb and pa<=pc else (bb if pb<=pc else c2); v=line[x]+pr
            cur[x]=v&255
        out[y]=cur; prev=cur
    img=out.reshape(h,w,ch)
    return img[...,:3] if ch>=3 else np.repeat(img,3,axis=2)
WEAK_TEXTURE = 4
def texture(img):
    """`guidance::reach::texture` of an H x W x 3 image in 0..255 (float32 as here): the 7x7 mean
    |Sobel x| of its grey image, borders replicated."""
    g=0.299*img[...,0]+0.587*img[...,1]+0.114*img[...,2]
    gp=np.pad(g,1,mode='edge'); dx=gp[:,2:]-gp[:,:-2]; s=np.abs(dx[:-2]+2*dx[1:-1]+dx[2:])
    sp=np.pad(s,3,mode='edge'); k=np.zeros_like(s)
    for a in range(7):
        for b in range(7): k+=sp[a:a+s.shape[0],b:b+s.shape[1]]
    return k/49
if __name__ == "__main__":
    for path in sys.argv[1:]:
        tex=texture(png(path).astype(np.float32))
        print(path, 'weak share %.2f %%'%(100*(tex<WEAK_TEXTURE).mean()))
